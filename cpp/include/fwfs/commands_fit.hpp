// fwfs/commands_fit.hpp -- NOPE's regularised commands fit (docs/spec.md section 5.5):
// the mirror commands of NOPE's phase phi, regularised by a Laplacian prior centred on
// the seed's commands c0 (whose phase is phi0 = H c0),
//
//     c = argmin ||H c - phi||_P^2 + mu ||L (c - c0)||^2 + eps ||c - c0||^2
//       = c0 + (H_P^T H_P + mu L^T L + eps I)^-1 H_P^T (d - mean(d)),   d = (phi - phi0) on P
//
// P the pupil's pixels, H_P the mirror's influence on them, L the actuator Laplacian,
// mu = prior trace(H_P^T H_P) / trace(L^T L), eps = max(r, 1e-9) mean(diag(H_P^T H_P))
// with r the mirror's own relative Tikhonov floor (with an actuator at every pixel
// corner the waffle mode is invisible at pixel centres, so H_P^T H_P alone is
// singular). The piston of d is removed: it is neither sensed nor commanded. The sparse
// SPD system is factorised once; fit() does not allocate. The mirror's frozen actuators
// (FriedDM's frozen(): stuck ones) keep c = c0: their rows and columns leave the system,
// which is the same quadratic with c - c0 fixed at 0 there.
//
// The real-time solve (supernodal.hpp): the actuators are ordered by a nested dissection
// of their grid (the couplings of the normal matrix reach `reach` actuators, read off
// its pattern), L D L^T is stored in dense supernodes in S, and H_P^T is kept row by
// row in that order with the grid pixels' indices, so the gather of d, the piston
// removal and the permutation are one pass. S = float halves the factor's memory
// traffic and its error is small (cond ~18 at the ELT case: ~cond x 2^-24 ~ 1e-6
// relative, tested). Whether that costs Strehl was measured in paired closed loops
// (bench/fit_precision_loops.py, README "The commands fit in float32"): 384 pairs (4 and
// 8 m, R 9.7 / 15.7 cm and K 15.7 cm, MVM and PCuReD seeds) differ by +0.0002 +- 0.0012
// on average (R 15.7 cm alone: -0.0015 +- 0.0006); single R-band 9.7 cm loops move by up
// to 0.2 either way (those loops amplify any rounding change). `refine` > 0 adds steps of iterative refinement: the right-hand
// side and the residual b - A x in double (A kept in double, rows in elimination order),
// each correction solved with the float factor: double accuracy (measured 1e-14; the
// same Strehl as the double solve in all 384 pairs), but each step costs a second float
// solve and the product with A, so it is slower than the double solve (measured 1.4x).
// The pipeline's choice: PipelineOptions::fit_precision. With a pool, the H_P^T product
// (and A's) is split by actuator rows and the solve's two top subtrees run on two
// threads: every output is the same operations in the same order whatever the split
// (the same bits with 1 or 2 threads).
#pragma once

#include <Eigen/Core>
#include <Eigen/Sparse>

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <stdexcept>
#include <string>
#include <vector>

#include "mirror.hpp"
#include "pool.hpp"
#include "supernodal.hpp"

namespace fwfs {

/// T: the pipeline's precision; S: the solve's (storage of L and H_P^T, arithmetic).
template <class T, class S = double>
class CommandsFit {
 public:
  /// dm: the mirror on the model's grid; prior: the relative weight of the Laplacian
  /// prior (>= 0; 0 is the plain least-squares fit above the floor).
  /// refine: steps of iterative refinement (0, 1 or 2): the right-hand side and the
  /// residual of the normal equations in double, each correction solved in S (with S =
  /// float: double accuracy from a float factor, see the note on precision).
  CommandsFit(const FriedDM<T>& dm, double prior, int refine = 0) : pupil_(dm.pupil_pixels()), refine_(refine) {
    if (!(std::isfinite(prior) && prior >= 0))
      throw std::invalid_argument("prior: must be finite and >= 0, got " + std::to_string(prior));
    if (refine < 0 || refine > kMaxRefine)
      throw std::invalid_argument("refine: expected 0 to " + std::to_string(kMaxRefine) + " steps, got " +
                                  std::to_string(refine));
    const auto na = static_cast<Eigen::Index>(dm.actuators());
    const auto np = static_cast<Eigen::Index>(pupil_.size());
    const auto& H = dm.influence();  // grid pixels x actuators, row-major
    std::vector<Eigen::Triplet<double>> t;
    for (Eigen::Index k = 0; k < np; ++k)
      for (typename std::decay_t<decltype(H)>::InnerIterator it(H, pupil_[static_cast<std::size_t>(k)]); it; ++it)
        t.emplace_back(it.col(), k, double(it.value()));
    Eigen::SparseMatrix<double> hpt(na, np);
    hpt.setFromTriplets(t.begin(), t.end());
    Eigen::SparseMatrix<double> A = hpt * hpt.transpose();
    const auto L = dm.laplacian();
    const Eigen::SparseMatrix<double> LtL = L.transpose() * L;
    double trace_h = 0, trace_l = 0;
    for (Eigen::Index i = 0; i < na; ++i) trace_h += A.coeff(i, i), trace_l += LtL.coeff(i, i);
    mu_ = prior * trace_h / trace_l;
    eps_ = std::max(dm.regularisation(), 1e-9) * trace_h / static_cast<double>(na);
    A += mu_ * LtL;
    for (Eigen::Index i = 0; i < na; ++i) A.coeffRef(i, i) += eps_;
    const auto& frozen = dm.frozen();
    if (std::find(frozen.begin(), frozen.end(), 1) != frozen.end()) {
      const auto keep = [&](Eigen::Index i) { return frozen[static_cast<std::size_t>(i)] == 0; };
      A.prune([&](Eigen::Index r, Eigen::Index c, double) { return keep(r) && keep(c); });
      hpt.prune([&](Eigen::Index r, Eigen::Index, double) { return keep(r); });
      for (Eigen::Index i = 0; i < na; ++i)
        if (!keep(i)) A.coeffRef(i, i) = 1.0;
    }
    // the elimination order: a nested dissection of the actuator grid
    const int side = dm.subapertures() + 1;
    std::vector<int> ys(static_cast<std::size_t>(na)), xs(static_cast<std::size_t>(na));
    for (Eigen::Index a = 0; a < na; ++a)
      ys[static_cast<std::size_t>(a)] = dm.active()[static_cast<std::size_t>(a)] / side,
      xs[static_cast<std::size_t>(a)] = dm.active()[static_cast<std::size_t>(a)] % side;
    int reach = 1;
    for (Eigen::Index j = 0; j < A.outerSize(); ++j)
      for (Eigen::SparseMatrix<double>::InnerIterator it(A, j); it; ++it) {
        const auto r = static_cast<std::size_t>(it.row()), c = static_cast<std::size_t>(j);
        reach = std::max({reach, std::abs(ys[r] - ys[c]), std::abs(xs[r] - xs[c])});
      }
    const GridOrdering g = nested_dissection(ys, xs, reach);
    position_.resize(static_cast<std::size_t>(na));
    for (Eigen::Index p = 0; p < na; ++p) position_[static_cast<std::size_t>(g.order[static_cast<std::size_t>(p)])] = static_cast<int>(p);
    Eigen::PermutationMatrix<Eigen::Dynamic, Eigen::Dynamic, int> P(na);
    for (Eigen::Index a = 0; a < na; ++a) P.indices()[a] = position_[static_cast<std::size_t>(a)];
    Eigen::SparseMatrix<double> Ap;
    Ap = A.twistedBy(P);
    ldlt_.compute(Ap, g.first_end, g.second_end, "CommandsFit: the fit's normal matrix");
    // H_P^T row by row in elimination order, on the grid's pixel indices
    const Eigen::SparseMatrix<double, Eigen::RowMajor> rows = hpt;
    row_start_.assign(static_cast<std::size_t>(na) + 1, 0);
    for (Eigen::Index p = 0; p < na; ++p) {
      const Eigen::Index a = g.order[static_cast<std::size_t>(p)];
      row_start_[static_cast<std::size_t>(p) + 1] = row_start_[static_cast<std::size_t>(p)] + static_cast<std::size_t>(rows.row(a).nonZeros());
    }
    row_pixel_.resize(row_start_.back());
    row_weight_.resize(row_start_.back());
    for (Eigen::Index p = 0; p < na; ++p) {
      std::size_t k = row_start_[static_cast<std::size_t>(p)];
      for (Eigen::SparseMatrix<double, Eigen::RowMajor>::InnerIterator it(rows, g.order[static_cast<std::size_t>(p)]); it; ++it, ++k) {
        row_pixel_[k] = static_cast<int>(pupil_[static_cast<std::size_t>(it.col())]);
        row_weight_[k] = static_cast<S>(it.value());
      }
    }
    x_.assign(static_cast<std::size_t>(na), S(0));
    if (refine_ > 0) {
      // the normal matrix in elimination order, row by row (it is symmetric: its
      // compressed columns are its rows), and H_P^T's weights in double
      a_start_.assign(static_cast<std::size_t>(na) + 1, 0);
      a_col_.clear(), a_val_.clear();
      for (Eigen::Index p = 0; p < na; ++p) {
        for (Eigen::SparseMatrix<double>::InnerIterator it(Ap, p); it; ++it)
          a_col_.push_back(static_cast<int>(it.row())), a_val_.push_back(it.value());
        a_start_[static_cast<std::size_t>(p) + 1] = a_col_.size();
      }
      weight_d_.resize(row_start_.back());
      for (Eigen::Index p = 0; p < na; ++p) {
        std::size_t k = row_start_[static_cast<std::size_t>(p)];
        for (Eigen::SparseMatrix<double, Eigen::RowMajor>::InnerIterator it(rows, g.order[static_cast<std::size_t>(p)]); it; ++it, ++k)
          weight_d_[k] = it.value();
      }
      b_.assign(static_cast<std::size_t>(na), 0.0);
      xd_.assign(static_cast<std::size_t>(na), 0.0);
    }
  }

  int actuators() const noexcept { return static_cast<int>(x_.size()); }
  /// The prior's absolute weight mu and the Tikhonov floor eps.
  double prior_weight() const noexcept { return mu_; }
  double floor() const noexcept { return eps_; }
  /// The solve's factor: entries of L and supernodes (for the benchmarks).
  std::size_t factor_entries() const noexcept { return ldlt_.factor_entries(); }
  std::size_t supernodes() const noexcept { return ldlt_.supernodes(); }
  /// Entries of H_P^T.
  std::size_t influence_entries() const noexcept { return row_pixel_.size(); }
  /// Steps of iterative refinement (constructor's refine).
  int refinement() const noexcept { return refine_; }
  static constexpr int kMaxRefine = 2;

  /// c = c0 + the regularised fit of phi - phi0 (phases on the mirror's grid, c0 and c
  /// of actuators() values; c may alias c0), split over `pool` when given (the same
  /// bits with any pool or none). No allocation.
  void fit(const T* phi, const T* phi0, const T* c0, T* c, const Pool* pool = nullptr) noexcept {
    const std::size_t np = pupil_.size(), na = x_.size();
    double mean = 0;
    for (std::size_t k = 0; k < np; ++k) {
      const auto i = pupil_[k];
      mean += double(phi[i]) - double(phi0[i]);
    }
    if (refine_ > 0) return fit_refined(phi, phi0, c0, c, mean / static_cast<double>(np), pool);
    S* x = x_.data();
    rhs(row_weight_.data(), phi, phi0, static_cast<S>(mean / static_cast<double>(np)), x, pool);
    ldlt_.solve(x, pool);
    for (std::size_t a = 0; a < na; ++a) c[a] = static_cast<T>(S(c0[a]) + x[position_[a]]);
  }

 private:
  // the fit with refine_ steps: b = H_P^T (d - m) and x in double; x = solve_S(b), then
  // refine_ times r = b - A x (double), x += solve_S(r). Each row's sum is one thread's
  // fixed sequence: the same bits with any split.
  // the right-hand side H_P^T (d - m) in elimination order, summed in R with the
  // weights w (H_P^T's, stored in R): out[p] in R and x_[p] its value in S (out may be x_)
  template <class R>
  void rhs(const R* w, const T* phi, const T* phi0, R m, R* out, const Pool* pool) noexcept {
    S* x = x_.data();
    detail::parallel_for(pool, x_.size(), 512, [&](std::size_t lo, std::size_t hi, int) {
      for (std::size_t p = lo; p < hi; ++p) {
        R v = 0;
        for (std::size_t k = row_start_[p]; k < row_start_[p + 1]; ++k) {
          const int i = row_pixel_[k];
          v += w[k] * ((R(phi[i]) - R(phi0[i])) - m);
        }
        out[p] = v;
        x[p] = static_cast<S>(v);
      }
    });
  }

  void fit_refined(const T* phi, const T* phi0, const T* c0, T* c, double m, const Pool* pool) noexcept {
    const std::size_t na = x_.size();
    double* b = b_.data();
    double* xd = xd_.data();
    S* x = x_.data();
    rhs(weight_d_.data(), phi, phi0, m, b, pool);
    ldlt_.solve(x, pool);
    for (std::size_t p = 0; p < na; ++p) xd[p] = double(x[p]);
    for (int step = 0; step < refine_; ++step) {
      detail::parallel_for(pool, na, 512, [&](std::size_t lo, std::size_t hi, int) {
        for (std::size_t p = lo; p < hi; ++p) {
          double v = b[p];
          for (std::size_t k = a_start_[p]; k < a_start_[p + 1]; ++k) v -= a_val_[k] * xd[a_col_[k]];
          x[p] = static_cast<S>(v);
        }
      });
      ldlt_.solve(x, pool);
      for (std::size_t p = 0; p < na; ++p) xd[p] += double(x[p]);
    }
    for (std::size_t a = 0; a < na; ++a) c[a] = static_cast<T>(double(c0[a]) + xd[position_[a]]);
  }

  std::vector<Eigen::Index> pupil_;
  std::vector<int> position_;            // actuator a's place in the elimination order
  std::vector<std::size_t> row_start_;   // H_P^T, row p (elimination order) = entries [row_start_[p], row_start_[p + 1])
  std::vector<int> row_pixel_;           // ... their grid pixels
  std::vector<S> row_weight_;            // ... and influences
  SupernodalLdlt<S> ldlt_;
  double mu_ = 0, eps_ = 0;
  std::vector<S> x_;
  int refine_ = 0;
  // refinement only: the normal matrix (elimination order, rows), H_P^T in double, b, x
  std::vector<std::size_t> a_start_;
  std::vector<int> a_col_;
  std::vector<double> a_val_, weight_d_, b_, xd_;
};

}  // namespace fwfs
