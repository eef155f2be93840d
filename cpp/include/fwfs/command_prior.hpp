// fwfs/command_prior.hpp -- what the two command-space models (command_model.hpp, the
// definition; fine_model.hpp, its real-time form) share: their argument checks, their
// scaffolding (CommandModelBase: the sizes, the support, the residual) and the
// optional Laplacian prior mu ||L (c - c0)||^2 centred on c0, folded into the models' three
// terms so that Nope<Model> runs the regularised iteration:
//     residual:   ||s - F(c)||^2 + mu ||L (c - c0)||^2
//     adjoint:    F'(c)^* r - mu L^T L (c - c0)
//     derivative: ||F'(c) h||^2 + mu ||L h||^2   (the step's denominator)
// with mu = prior trace(H_P^T H_P) / trace(L^T L) (H_P: the mirror's influence on the fine
// pupil's pixels), L the mirror's actuator Laplacian. Buffers are made at construction;
// no call but the constructor allocates.
#pragma once

#include <Eigen/Core>
#include <Eigen/Sparse>

#include <cmath>
#include <cstddef>
#include <numeric>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "mirror.hpp"
#include "sensor.hpp"

namespace fwfs {

namespace detail {

/// Throws std::invalid_argument naming the argument unless the mirror is on the sensor's
/// grid, the oversampling `bin` >= 1 divides it, and `prior` is finite and >= 0.
template <class T>
void check_command_model(const FriedDM<T>& mirror, const Sensor<T>& sensor, int bin, double prior) {
  if (bin < 1) throw std::invalid_argument("bin: the oversampling must be >= 1, got " + std::to_string(bin));
  if (mirror.grid() != sensor.n())
    throw std::invalid_argument("mirror: its grid (" + std::to_string(mirror.grid()) + ") must be the sensor's (" +
                                std::to_string(sensor.n()) + ")");
  if (sensor.n() % bin != 0)
    throw std::invalid_argument("bin: must divide the sensor's grid " + std::to_string(sensor.n()));
  if (!(std::isfinite(prior) && prior >= 0)) throw std::invalid_argument("prior: must be finite and >= 0");
}

/// NOPE's data residual: r = s - r (r holding the model's frame F(c) on entry, n values)
/// in place; returns ||r||^2, accumulated in double in index order.
template <class T>
double subtract_from_data(const T* s, T* r, std::size_t n) noexcept {
  double rr = 0;
  for (std::size_t i = 0; i < n; ++i) {
    r[i] = s[i] - r[i];
    rr += double(r[i]) * r[i];
  }
  return rr;
}

/// ||x||^2 over n values, accumulated in double in index order.
template <class T>
double data_norm2(const T* x, std::size_t n) noexcept {
  double s = 0;
  for (std::size_t i = 0; i < n; ++i) s += double(x[i]) * x[i];
  return s;
}

/// The mirror's influence H_P on a set of pixels (pix: grid-pixel indices into the rows
/// of H, row-major grid pixels x actuators) in compact form: rows (pixel j -> its
/// actuators, entries [row_start[j], row_start[j + 1]) of row_act / row_val; for H_P c)
/// and columns (actuator a -> its pixels' places j in pix, entries
/// [col_start[a], col_start[a + 1]) of col_pix / col_val; for H_P^T v), each in the
/// order of H's stored entries. Built at construction of the models that use it.
template <class T>
struct CompactInfluence {
  std::vector<int> row_start, row_act, col_start, col_pix;
  std::vector<T> row_val, col_val;

  CompactInfluence() = default;
  CompactInfluence(const Eigen::SparseMatrix<T, Eigen::RowMajor>& H, const std::vector<Eigen::Index>& pix,
                   std::size_t actuators) {
    std::vector<std::vector<std::pair<int, T>>> cols(actuators);
    row_start.assign(1, 0);
    for (std::size_t j = 0; j < pix.size(); ++j) {
      for (typename Eigen::SparseMatrix<T, Eigen::RowMajor>::InnerIterator it(H, pix[j]); it; ++it) {
        row_act.push_back(static_cast<int>(it.col()));
        row_val.push_back(it.value());
        cols[static_cast<std::size_t>(it.col())].emplace_back(static_cast<int>(j), it.value());
      }
      row_start.push_back(static_cast<int>(row_act.size()));
    }
    col_start.assign(1, 0);
    for (const auto& c : cols) {
      for (const auto& e : c) col_pix.push_back(e.first), col_val.push_back(e.second);
      col_start.push_back(static_cast<int>(col_pix.size()));
    }
  }
};

}  // namespace detail

template <class T>
class CommandPrior {
 public:
  using Vector = Eigen::Matrix<T, Eigen::Dynamic, 1>;

  /// prior: relative weight (0: none, and every term below is 0 or leaves its input).
  CommandPrior(const FriedDM<T>& mirror, double prior) {
    if (!(prior > 0)) return;
    const auto na = static_cast<Eigen::Index>(mirror.actuators());
    L_ = mirror.laplacian().template cast<T>();
    const Eigen::SparseMatrix<double> LtL = mirror.laplacian().transpose() * mirror.laplacian();
    double tr = 0;
    for (Eigen::Index i = 0; i < LtL.rows(); ++i) tr += LtL.coeff(i, i);
    mu_ = prior * mirror.pupil_influence_norm2() / tr;
    centre_ = Vector::Zero(na);
    res_ = Vector::Zero(L_.rows());
    dir_ = Vector::Zero(L_.rows());
    work_ = Vector::Zero(na);
  }

  /// The prior's absolute weight mu (0 without a prior).
  double weight() const noexcept { return mu_; }

  /// Centres the prior on commands c0 (actuators()).
  void set_centre(const T* c0) noexcept {
    if (mu_ > 0) centre_ = Eigen::Map<const Vector>(c0, centre_.size());
  }

  /// The point c at which residual() and subtract_gradient() are taken; keeps L (c - c0)
  /// (the centre as set now).
  void set_point(const T* c) noexcept {
    if (!(mu_ > 0)) return;
    work_ = Eigen::Map<const Vector>(c, work_.size()) - centre_;
    res_.noalias() = L_ * work_;
  }

  /// mu ||L (c - c0)||^2 at the point.
  double residual() noexcept {
    if (!(mu_ > 0)) return 0.0;
    return mu_ * double(res_.squaredNorm());
  }

  /// g -= mu L^T L (c - c0) at the point.
  void subtract_gradient(T* g) noexcept {
    if (!(mu_ > 0)) return;
    work_.noalias() = L_.transpose() * res_;
    Eigen::Map<Vector>(g, work_.size()) -= static_cast<T>(mu_) * work_;
  }

  /// mu ||L h||^2.
  double direction_norm2(const T* h) noexcept {
    if (!(mu_ > 0)) return 0.0;
    dir_.noalias() = L_ * Eigen::Map<const Vector>(h, work_.size());
    return mu_ * double(dir_.squaredNorm());
  }

 private:
  double mu_ = 0;
  Eigen::SparseMatrix<T, Eigen::RowMajor> L_;
  Vector centre_, res_, dir_, work_;  // res_ = L (c - c0) at the point
};

/// The scaffolding of a command-space model (CRTP: Derived provides frame(T* out), the
/// noise-free detector frame at the current point): its sizes, its support (every
/// actuator), the prior's centre and weight, and NOPE's residual (frame, difference,
/// norm, the prior's rows). The argument checks run at construction.
template <class Derived, class T>
class CommandModelBase {
 public:
  using Real = T;
  using Vector = Eigen::Matrix<T, Eigen::Dynamic, 1>;

  int n() const noexcept { return n_; }
  int bin() const noexcept { return m_; }
  /// The prior's absolute weight mu (0 without a prior).
  double prior_weight() const noexcept { return prior_.weight(); }
  /// Centres the prior on commands c0 (actuators()); without a prior this does nothing.
  void set_prior_centre(const T* c0) noexcept { prior_.set_centre(c0); }

  // ---- NOPE's model interface (nope.hpp) ----
  std::size_t unknowns() const noexcept { return na_; }
  std::size_t data_size() const noexcept { return static_cast<std::size_t>(n_) * n_; }
  const std::vector<Eigen::Index>& support() const noexcept { return support_; }

  double residual(const T* s, T* r) noexcept {
    static_cast<Derived&>(*this).frame(r);
    return detail::subtract_from_data(s, r, data_size()) + prior_.residual();
  }

 protected:
  CommandModelBase(const FriedDM<T>& mirror, const Sensor<T>& sensor, int bin, double prior)
      : m_(bin), na_(static_cast<std::size_t>(mirror.actuators())), prior_(mirror, prior) {
    detail::check_command_model(mirror, sensor, bin, prior);
    n_ = sensor.n() / bin;
    support_.resize(na_);
    std::iota(support_.begin(), support_.end(), Eigen::Index(0));
  }

  /// ||out||^2 over the detector frame (a derivative F'(c) h) plus the prior's mu ||L h||^2.
  double direction_norm2(const T* out, const T* h) noexcept {
    return detail::data_norm2(out, data_size()) + prior_.direction_norm2(h);
  }

  int m_, n_ = 0;
  std::size_t na_;
  std::vector<Eigen::Index> support_;
  CommandPrior<T> prior_;
};

}  // namespace fwfs
