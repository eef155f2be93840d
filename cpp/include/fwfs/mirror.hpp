// fwfs/mirror.hpp -- a deformable mirror in Fried geometry (docs/spec.md section 5).
//
// n x n subapertures span the pupil's bounding box on an M x M grid (pitch p = box/n
// pixels); (n+1) x (n+1) actuators sit at the subaperture corners. An actuator is
// active when a pupil pixel lies within one pitch of it along both axes (its bilinear
// footprint touches the pupil). Influence functions: bilinear (default),
//     h(y, x) = max(0, 1 - |y - ya|/p) max(0, 1 - |x - xa|/p),
// or Gaussian with coupling c (the influence at the neighbouring actuator),
//     h = c^(((y - ya)^2 + (x - xa)^2) / p^2), cut below 1e-4.
// phase = H c on the whole grid; fit(phase) = argmin_c sum_pupil (H c - phase)^2 +
// eps ||c||^2, eps = regularisation * mean(diag(H^T H)), factorised once (sparse LDL^T);
// phase_adjoint(phase) = H^T phase; laplacian() the discrete Laplacian on the actuator
// grid (the prior of the MVM and of the commands fits). No call but laplacian()
// allocates.
//
// Registration: shift_y, shift_x [grid pixels] move every actuator (the mirror as the
// sensor sees it, e.g. a pupil misregistration identified on the instrument); the
// active actuators are those of the unshifted mirror (the same command vector).
// frozen: actuators (indices i (n+1) + j, a subset of the active ones) that do not
// move (a stuck actuator): the commands fits leave them at their seed's value.
#pragma once

#include <Eigen/Core>
#include <Eigen/Sparse>

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "ldlt.hpp"
#include "pool.hpp"

namespace fwfs {

enum class Influence { Bilinear, Gaussian };

/// Options of a Fried mirror. All defaults live here.
struct MirrorOptions {
  Influence influence = Influence::Bilinear;  ///< influence-function shape
  double coupling = 0.15;                      ///< Gaussian: influence at the neighbouring actuator, in (0, 1)
  double regularisation = 1e-6;                ///< fit: Tikhonov weight relative to mean diag(H^T H)
  std::vector<int> active;                     ///< indices i (n+1) + j of the active actuators; empty = from the pupil
  double shift_y = 0, shift_x = 0;             ///< registration: every actuator moved by this [grid pixels]
  std::vector<int> frozen;                     ///< indices i (n+1) + j of active actuators that do not move
};

/// The largest registration shift a mirror accepts [grid pixels] (a misregistration is a
/// fraction of a pitch; this bound only keeps a damaged value from being obeyed).
inline constexpr double max_mirror_shift = 1e4;

template <class T>
class FriedDM {
 public:
  FriedDM(int n, int grid, const T* pupil, const MirrorOptions& opt = {}) : n_(n), m_(grid) {
    if (n < 1) throw std::invalid_argument("n: subapertures across must be >= 1, got " + std::to_string(n));
    if (grid < 2) throw std::invalid_argument("pupil: grid must be >= 2 pixels");
    if (opt.influence == Influence::Gaussian && !(opt.coupling > 0 && opt.coupling < 1))
      throw std::invalid_argument("coupling: must be in (0, 1), got " + std::to_string(opt.coupling));
    if (!(opt.regularisation >= 0) || !std::isfinite(opt.regularisation))
      throw std::invalid_argument("regularisation: must be finite and >= 0");
    for (double v : {opt.shift_y, opt.shift_x})
      if (!(std::abs(v) <= max_mirror_shift))
        throw std::invalid_argument("shift: expected finite values of at most " + std::to_string(max_mirror_shift) +
                                    " pixels, got " + std::to_string(v));
    int r0 = grid, r1 = -1, c0 = grid, c1 = -1;
    for (int y = 0; y < grid; ++y)
      for (int x = 0; x < grid; ++x)
        if (pupil[static_cast<std::size_t>(y) * grid + x] > 0) {
          r0 = std::min(r0, y), r1 = std::max(r1, y), c0 = std::min(c0, x), c1 = std::max(c1, x);
          pupil_.push_back(static_cast<Eigen::Index>(y) * grid + x);
        }
    if (pupil_.empty()) throw std::invalid_argument("pupil: has no pixel > 0");
    for (int a : opt.active)
      if (a < 0 || a >= (n + 1) * (n + 1)) throw std::invalid_argument("active: index outside the actuator grid");
    const double box = std::max(r1 - r0 + 1, c1 - c0 + 1);
    pitch_ = box / n;
    // actuator positions [grid pixels]; pixel k's centre is at k
    const double y0 = r0 - 0.5, x0 = c0 - 0.5;
    for (int i = 0; i <= n; ++i)
      for (int j = 0; j <= n; ++j) {
        const double ya = y0 + i * pitch_, xa = x0 + j * pitch_;
        bool touches = false;
        for (auto k : pupil_) {
          if (!opt.active.empty()) break;
          const double y = double(k / grid), x = double(k % grid);
          if (std::abs(y - ya) < pitch_ && std::abs(x - xa) < pitch_) {
            touches = true;
            break;
          }
        }
        if (!opt.active.empty())
          touches = std::find(opt.active.begin(), opt.active.end(), i * (n + 1) + j) != opt.active.end();
        if (touches) {
          active_.push_back(i * (n + 1) + j);
          pos_y_.push_back(ya + opt.shift_y);
          pos_x_.push_back(xa + opt.shift_x);
        }
      }
    shift_y_ = opt.shift_y, shift_x_ = opt.shift_x;
    frozen_.assign(active_.size(), 0);
    for (int f : opt.frozen) {
      const auto it = std::find(active_.begin(), active_.end(), f);
      if (it == active_.end())
        throw std::invalid_argument("frozen: actuator " + std::to_string(f) + " is not an active one");
      frozen_[static_cast<std::size_t>(it - active_.begin())] = 1;
    }
    // influence matrix
    const double reach = opt.influence == Influence::Bilinear
                             ? pitch_
                             : pitch_ * std::sqrt(std::log(1e-4) / std::log(opt.coupling));
    std::vector<Eigen::Triplet<double>> trip;
    for (std::size_t a = 0; a < active_.size(); ++a) {
      const int ylo = std::max(0, int(std::floor(pos_y_[a] - reach))), yhi = std::min(grid - 1, int(std::ceil(pos_y_[a] + reach)));
      const int xlo = std::max(0, int(std::floor(pos_x_[a] - reach))), xhi = std::min(grid - 1, int(std::ceil(pos_x_[a] + reach)));
      for (int y = ylo; y <= yhi; ++y)
        for (int x = xlo; x <= xhi; ++x) {
          const double dy = (y - pos_y_[a]) / pitch_, dx = (x - pos_x_[a]) / pitch_;
          double v;
          if (opt.influence == Influence::Bilinear)
            v = std::max(0.0, 1 - std::abs(dy)) * std::max(0.0, 1 - std::abs(dx));
          else
            v = std::pow(opt.coupling, dy * dy + dx * dx), v = v < 1e-4 ? 0.0 : v;
          if (v > 0) trip.emplace_back(static_cast<Eigen::Index>(y) * grid + x, static_cast<Eigen::Index>(a), v);
        }
    }
    const auto na = static_cast<Eigen::Index>(active_.size());
    Eigen::SparseMatrix<double> H(static_cast<Eigen::Index>(grid) * grid, na);
    H.setFromTriplets(trip.begin(), trip.end());
    H_ = H.cast<T>();
    H_.makeCompressed();
    // the grid's rows with an influence: runs [first, end) of consecutive non-empty rows
    // (phase() computes those and zeroes the rest)
    for (Eigen::Index r = 0; r < H_.rows(); ++r) {
      if (H_.outerIndexPtr()[r + 1] == H_.outerIndexPtr()[r]) continue;
      if (!runs_.empty() && runs_.back().second == r)
        runs_.back().second = r + 1;
      else
        runs_.emplace_back(r, r + 1);
    }
    // the fit's normal equations on the pupil's pixels
    Eigen::SparseMatrix<double> Hp(static_cast<Eigen::Index>(pupil_.size()), na);
    {
      std::vector<Eigen::Index> row_of(static_cast<std::size_t>(grid) * grid, -1);
      for (std::size_t k = 0; k < pupil_.size(); ++k) row_of[pupil_[k]] = static_cast<Eigen::Index>(k);
      std::vector<Eigen::Triplet<double>> tp;
      for (Eigen::Index c = 0; c < H.outerSize(); ++c)
        for (Eigen::SparseMatrix<double>::InnerIterator it(H, c); it; ++it)
          if (row_of[it.row()] >= 0) tp.emplace_back(row_of[it.row()], c, it.value());
      Hp.setFromTriplets(tp.begin(), tp.end());
    }
    hpt_ = Hp.transpose();
    pupil_influence_norm2_ = Hp.squaredNorm();
    Eigen::SparseMatrix<double> A = hpt_ * Hp;
    regularisation_ = opt.regularisation;
    const double eps = opt.regularisation * A.diagonal().mean();
    for (Eigen::Index i = 0; i < na; ++i) A.coeffRef(i, i) += eps;
    ldlt_.compute(A, "FriedDM: the fit's normal matrix");
    phase_p_.resize(static_cast<Eigen::Index>(pupil_.size()));
    rhs_.resize(na);
  }

  int subapertures() const noexcept { return n_; }
  int grid() const noexcept { return m_; }
  double pitch() const noexcept { return pitch_; }  ///< [grid pixels]
  int actuators() const noexcept { return static_cast<int>(active_.size()); }
  /// Index i (n+1) + j on the (n+1) x (n+1) actuator grid of each active actuator.
  const std::vector<int>& active() const noexcept { return active_; }
  const std::vector<double>& positions_y() const noexcept { return pos_y_; }
  const std::vector<double>& positions_x() const noexcept { return pos_x_; }
  const Eigen::SparseMatrix<T, Eigen::RowMajor>& influence() const noexcept { return H_; }
  /// The pupil's pixels (row-major indices on the grid): the rows of the fits.
  const std::vector<Eigen::Index>& pupil_pixels() const noexcept { return pupil_; }
  /// The fit's Tikhonov weight relative to mean(diag(H_P^T H_P)).
  double regularisation() const noexcept { return regularisation_; }
  /// The registration shift [grid pixels].
  double shift_y() const noexcept { return shift_y_; }
  double shift_x() const noexcept { return shift_x_; }
  /// Per active actuator (command order): 1 when frozen.
  const std::vector<unsigned char>& frozen() const noexcept { return frozen_; }

  /// Mirror phase H c on the whole grid (M*M) for commands c (actuators()).
  void phase(const T* commands, T* out) const noexcept { phase_rows(commands, out, 0, static_cast<std::size_t>(H_.rows())); }
  /// The same, the grid's rows of H split over the pool's shares (each output pixel is
  /// the same dot product whatever the split: the same bits as phase(commands, out)).
  void phase(const T* commands, T* out, const Pool* pool) const noexcept {
    detail::parallel_for(pool, static_cast<std::size_t>(H_.rows()), 1024, [&](std::size_t b, std::size_t e, int) {
      phase_rows(commands, out, b, e);
    });
  }

  /// commands = H^T phase over the whole grid (M*M values in, actuators() out).
  void phase_adjoint(const T* phase, T* commands) const noexcept {
    Eigen::Map<Eigen::Matrix<T, Eigen::Dynamic, 1>> c(commands, H_.cols());
    c.noalias() = H_.transpose() * Eigen::Map<const Eigen::Matrix<T, Eigen::Dynamic, 1>>(phase, H_.rows());
  }

  /// trace(H_P^T H_P) = sum of squared influences over the pupil's pixels (the scale
  /// against which the priors of the commands fits are weighted).
  double pupil_influence_norm2() const noexcept { return pupil_influence_norm2_; }

  /// The discrete Laplacian L on the (n+1) x (n+1) actuator grid, restricted to the
  /// active actuators (actuators() x actuators()): 4 on the diagonal, -1 for each
  /// active 4-neighbour (inactive neighbours count as 0). Allocates (construction-time use).
  Eigen::SparseMatrix<double> laplacian() const {
    const int k = n_ + 1;
    std::vector<int> where(static_cast<std::size_t>(k) * k, -1);
    for (std::size_t a = 0; a < active_.size(); ++a) where[static_cast<std::size_t>(active_[a])] = static_cast<int>(a);
    std::vector<Eigen::Triplet<double>> t;
    for (std::size_t a = 0; a < active_.size(); ++a) {
      const int r = active_[a] / k, c = active_[a] % k;
      t.emplace_back(static_cast<Eigen::Index>(a), static_cast<Eigen::Index>(a), 4.0);
      const int nb[4][2] = {{r - 1, c}, {r + 1, c}, {r, c - 1}, {r, c + 1}};
      for (const auto& q : nb)
        if (q[0] >= 0 && q[0] < k && q[1] >= 0 && q[1] < k) {
          const int j = where[static_cast<std::size_t>(q[0]) * k + q[1]];
          if (j >= 0) t.emplace_back(static_cast<Eigen::Index>(a), j, -1.0);
        }
    }
    Eigen::SparseMatrix<double> L(actuators(), actuators());
    L.setFromTriplets(t.begin(), t.end());
    return L;
  }

  /// Rows [b, e) of H c: the rows outside the runs of non-empty rows are zero (most of
  /// the grid: the pupil's surroundings), each other one a dot product in the order of
  /// its stored entries (Eigen's order for a row-major product: the same bits).
  void phase_rows(const T* c, T* out, std::size_t b, std::size_t e) const noexcept {
    const auto* start = H_.outerIndexPtr();
    const auto* index = H_.innerIndexPtr();
    const T* value = H_.valuePtr();
    std::size_t r = b;
    for (const auto& run : runs_) {
      const auto r0 = static_cast<std::size_t>(run.first), r1 = static_cast<std::size_t>(run.second);
      if (r1 <= r) continue;
      if (r0 >= e) break;
      for (; r < r0; ++r) out[r] = T(0);
      for (const std::size_t stop = std::min(r1, e); r < stop; ++r) {
        T v = 0;
        for (auto k = start[r]; k < start[r + 1]; ++k) v += value[k] * c[index[k]];
        out[r] = v;
      }
    }
    for (; r < e; ++r) out[r] = T(0);
  }

  /// Least-squares commands for a phase (M*M) over the pupil's pixels.
  void fit(const T* phase, T* commands) noexcept {
    for (std::size_t k = 0; k < pupil_.size(); ++k) phase_p_[static_cast<Eigen::Index>(k)] = phase[pupil_[k]];
    rhs_.noalias() = hpt_ * phase_p_;
    ldlt_.solve(rhs_.data(), rhs_.data());
    for (Eigen::Index i = 0; i < rhs_.size(); ++i) commands[i] = static_cast<T>(rhs_[i]);
  }

 private:
  int n_, m_;
  double pitch_ = 1;
  std::vector<Eigen::Index> pupil_;
  std::vector<int> active_;
  std::vector<double> pos_y_, pos_x_;
  Eigen::SparseMatrix<T, Eigen::RowMajor> H_;
  std::vector<std::pair<Eigen::Index, Eigen::Index>> runs_;  // runs [first, end) of non-empty rows of H_
  Eigen::SparseMatrix<double> hpt_;
  double pupil_influence_norm2_ = 0, regularisation_ = 0;
  double shift_y_ = 0, shift_x_ = 0;
  std::vector<unsigned char> frozen_;
  SparseLdlt ldlt_;
  Eigen::VectorXd phase_p_, rhs_;
};

/// Former name, kept for source compatibility.
template <class T>
using FriedMirror [[deprecated("renamed fwfs::FriedDM")]] = FriedDM<T>;

}  // namespace fwfs
