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
#pragma once

#include <Eigen/Core>
#include <Eigen/Sparse>

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <stdexcept>
#include <string>
#include <vector>

#include "ldlt.hpp"
#include "mirror.hpp"

namespace fwfs {

template <class T>
class CommandsFit {
 public:
  /// dm: the mirror on the model's grid; prior: the relative weight of the Laplacian
  /// prior (>= 0; 0 is the plain least-squares fit above the floor).
  CommandsFit(const FriedDM<T>& dm, double prior) : pupil_(dm.pupil_pixels()) {
    if (!(std::isfinite(prior) && prior >= 0))
      throw std::invalid_argument("prior: must be finite and >= 0, got " + std::to_string(prior));
    const auto na = static_cast<Eigen::Index>(dm.actuators());
    const auto np = static_cast<Eigen::Index>(pupil_.size());
    const auto& H = dm.influence();  // grid pixels x actuators, row-major
    std::vector<Eigen::Triplet<double>> t;
    for (Eigen::Index k = 0; k < np; ++k)
      for (typename std::decay_t<decltype(H)>::InnerIterator it(H, pupil_[static_cast<std::size_t>(k)]); it; ++it)
        t.emplace_back(it.col(), k, double(it.value()));
    hpt_.resize(na, np);
    hpt_.setFromTriplets(t.begin(), t.end());
    Eigen::SparseMatrix<double> A = hpt_ * hpt_.transpose();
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
      hpt_.prune([&](Eigen::Index r, Eigen::Index, double) { return keep(r); });
      for (Eigen::Index i = 0; i < na; ++i)
        if (!keep(i)) A.coeffRef(i, i) = 1.0;
    }
    ldlt_.compute(A, "CommandsFit: the fit's normal matrix");
    delta_.resize(np);
    rhs_.resize(na);
  }

  int actuators() const noexcept { return static_cast<int>(rhs_.size()); }
  /// The prior's absolute weight mu and the Tikhonov floor eps.
  double prior_weight() const noexcept { return mu_; }
  double floor() const noexcept { return eps_; }

  /// c = c0 + the regularised fit of phi - phi0 (phases on the mirror's grid, c0 and c
  /// of actuators() values; c may alias c0). No allocation.
  void fit(const T* phi, const T* phi0, const T* c0, T* c) noexcept {
    const Eigen::Index np = delta_.size();
    double mean = 0;
    for (Eigen::Index k = 0; k < np; ++k) {
      const auto i = pupil_[static_cast<std::size_t>(k)];
      delta_[k] = double(phi[i]) - double(phi0[i]);
      mean += delta_[k];
    }
    delta_.array() -= mean / static_cast<double>(np);
    rhs_.noalias() = hpt_ * delta_;
    ldlt_.solve(rhs_.data(), rhs_.data());
    for (Eigen::Index a = 0; a < rhs_.size(); ++a) c[a] = static_cast<T>(double(c0[a]) + rhs_[a]);
  }

 private:
  std::vector<Eigen::Index> pupil_;
  Eigen::SparseMatrix<double> hpt_;  // H_P^T: actuators x pupil pixels
  SparseLdlt ldlt_;
  double mu_ = 0, eps_ = 0;
  Eigen::VectorXd delta_, rhs_;
};

}  // namespace fwfs
