// fwfs/nope.hpp -- NOPE, the non-linear reconstructor: non-linear Landweber iteration
// with Nesterov acceleration and a steepest-descent step (paper eq. n2, SPEC section 4).
//
// Start phi_0 = phi_{-1} (flat, a given phase, or the previous call's result). For
// k = 0, 1, ...:
//     psi_k   = phi_k + (k-1)/(k+alpha-1) (phi_k - phi_{k-1})        alpha >= 3
//     r_k     = s - I(psi_k)
//     g_k     = I'(psi_k)^* r_k            (band variant: g_k <- w_b P_b g_k, b = k mod B)
//     omega_k = ||g_k||^2 / ||I'(psi_k) g_k||_W^2                   (or a fixed step)
//     phi_k+1 = psi_k + omega_k g_k
// Norms on the detector are weighted by the sensor's pixel weights W. Stopping: a fixed
// count, or the discrepancy principle ||r_k||_W <= tau delta (tau > 1) with the count as
// a cap; then psi_k, the point whose residual met the bound, is returned.
//
// Guards: a non-finite frame ends the call before any iteration; a zero or non-finite
// step denominator, a non-finite step or a non-finite new iterate ends it with the
// last finite iterate. The result is always finite and the warm-start state is only
// replaced by a finite result.
//
// Cost per iteration: 3 + 3 n_c FFTs (set_phase 1 + n_c, adjoint n_c + 1, derivative
// 1 + n_c), plus 2 per iteration with bands. No allocation in reconstruct().
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "fft.hpp"
#include "sensor.hpp"

namespace fwfs {

/// Step rule of NOPE.
enum class StepRule { SteepestDescent, Fixed };

/// How a reconstruct() call ended.
enum class NopeStatus : int {
  Completed = 0,       ///< ran the requested number of iterations
  Discrepancy = 1,     ///< stopped by the discrepancy principle
  ZeroStep = 2,        ///< the step denominator ||I' g||^2 was zero (e.g. g = 0: stationary point)
  NonFiniteStep = 3,   ///< the step or the new iterate was not finite
  NonFiniteFrame = 4,  ///< the frame had NaN/inf: no iteration was done
};

inline const char* to_string(NopeStatus s) {
  switch (s) {
    case NopeStatus::Completed: return "completed";
    case NopeStatus::Discrepancy: return "discrepancy";
    case NopeStatus::ZeroStep: return "zero_step";
    case NopeStatus::NonFiniteStep: return "non_finite_step";
    case NopeStatus::NonFiniteFrame: return "non_finite_frame";
  }
  return "unknown";
}

/// One band of the frequency-dependent variant: the update direction is filtered by
/// `filter` (n*n real, FFT order, over the phase grid's spatial frequencies) and scaled
/// by `weight`, then restricted to the pupil.
struct NopeBand {
  std::vector<double> filter;  ///< [dimensionless] transfer function, FFT order
  double weight = 1.0;         ///< [dimensionless]
};

/// Options of NOPE. All defaults live here.
struct NopeOptions {
  int iterations = 10;                          ///< iteration count, or the cap with the discrepancy principle
  double alpha = 3.0;                           ///< Nesterov parameter, >= 3
  StepRule step = StepRule::SteepestDescent;    ///< step rule
  double fixed_step = 1.0;                      ///< omega for StepRule::Fixed [rad^2 / frame units^2]
  double tau = 0.0;                             ///< discrepancy factor (> 1), 0 = fixed count
  double delta = 0.0;                           ///< noise level ||s - s_exact||_W [frame units]
  bool warm_start = false;                      ///< start from the previous call's result
  std::vector<NopeBand> bands;                  ///< frequency-dependent variant, cyclic; empty = off
};

/// Per-call report. residual_norms points to `residuals` values ||s - I(psi_k)||_W, one
/// per evaluated residual, held by the solver until its next call.
template <class T>
struct NopeReport {
  int iterations = 0;  ///< updates applied
  int residuals = 0;   ///< residual norms evaluated (iterations, +1 when a guard or the discrepancy stopped)
  NopeStatus status = NopeStatus::Completed;
  const double* residual_norms = nullptr;
};

template <class T>
class Nope {
 public:
  using Complex = std::complex<T>;

  /// The sensor is used (not copied) and must outlive the solver.
  Nope(Sensor<T>& sensor, NopeOptions opt = {})
      : sensor_(sensor),
        opt_(std::move(opt)),
        n_(sensor.n()),
        nn_(static_cast<std::size_t>(n_) * n_),
        phi_(nn_),
        prev_(nn_),
        psi_(nn_),
        r_(nn_),
        g_(nn_),
        dg_(nn_),
        warm_(nn_),
        residuals_(static_cast<std::size_t>(std::max(opt_.iterations, 0)), 0.0) {
    if (opt_.iterations < 1)
      throw std::invalid_argument("iterations: must be >= 1, got " + std::to_string(opt_.iterations));
    if (!(opt_.alpha >= 3.0) || !std::isfinite(opt_.alpha))
      throw std::invalid_argument("alpha: must be finite and >= 3, got " + std::to_string(opt_.alpha));
    if (opt_.step == StepRule::Fixed && !(std::isfinite(opt_.fixed_step) && opt_.fixed_step > 0))
      throw std::invalid_argument("fixed_step: must be finite and > 0");
    if (opt_.tau != 0.0 && !(std::isfinite(opt_.tau) && opt_.tau > 1.0))
      throw std::invalid_argument("tau: the discrepancy principle needs tau > 1, got " + std::to_string(opt_.tau));
    if (opt_.tau != 0.0 && !(std::isfinite(opt_.delta) && opt_.delta >= 0.0))
      throw std::invalid_argument("delta: the noise level must be finite and >= 0");
    const T* p = sensor.pupil();
    for (std::size_t i = 0; i < nn_; ++i) support_.push_back(p[i] != T(0) ? T(1) : T(0));
    if (!opt_.bands.empty()) {
      band_work_ = AlignedBuffer<Complex>(nn_);
      for (std::size_t b = 0; b < opt_.bands.size(); ++b) {
        const auto& band = opt_.bands[b];
        if (band.filter.size() != nn_)
          throw std::invalid_argument("bands: band " + std::to_string(b) + " filter must have N*N values");
        if (!std::isfinite(band.weight)) throw std::invalid_argument("bands: weights must be finite");
        AlignedBuffer<T> f(nn_);
        for (std::size_t i = 0; i < nn_; ++i) {
          if (!std::isfinite(band.filter[i])) throw std::invalid_argument("bands: filters must be finite");
          f[i] = static_cast<T>(band.filter[i] * band.weight / static_cast<double>(nn_));
        }
        band_filters_.push_back(std::move(f));
      }
    }
  }

  const NopeOptions& options() const noexcept { return opt_; }
  /// True when an FFT plan of the solver or its sensor may allocate at execution.
  bool fft_may_allocate() const { return sensor_.fft_may_allocate(); }
  bool has_warm_state() const noexcept { return has_warm_; }
  /// Forgets the warm-start state: the next call starts flat (or from phi0).
  void reset() noexcept { has_warm_ = false; }

  /// Reconstructs the phase [rad] from a frame s (n*n, model units: background
  /// subtracted and scaled to the model's flux). phi0 (n*n) overrides the start; else
  /// the warm state when warm_start is set, else flat. Writes the result to out (n*n;
  /// may alias phi0); `history`, when given, receives iteration k's iterate phi_{k+1}
  /// at history + k*n*n (iterations * n*n values).
  NopeReport<T> reconstruct(const T* frame, const T* phi0, T* out, T* history = nullptr) noexcept {
    NopeReport<T> rep;
    rep.residual_norms = residuals_.data();
    // the start
    if (phi0)
      copy(phi0, phi_.data());
    else if (opt_.warm_start && has_warm_)
      copy(warm_.data(), phi_.data());
    else
      fill(phi_.data(), T(0));
    copy(phi_.data(), prev_.data());
    for (std::size_t i = 0; i < nn_; ++i)
      if (!std::isfinite(frame[i])) {
        rep.status = NopeStatus::NonFiniteFrame;
        finish(out, /*store=*/false);
        return rep;
      }
    const bool discrepancy = opt_.tau > 0.0;
    const double bound = opt_.tau * opt_.delta;
    const auto& sup = sensor_.support();  // the phase lives on the pupil's pixels
    const std::size_t ns = sup.size();
    for (int k = 0; k < opt_.iterations; ++k) {
      const T beta = static_cast<T>((k - 1.0) / (k + opt_.alpha - 1.0));
      T *phi = phi_.data(), *prev = prev_.data(), *psi = psi_.data(), *g = g_.data();
      for (std::size_t j = 0; j < ns; ++j) {
        const auto i = sup[j];
        psi[i] = phi[i] + beta * (phi[i] - prev[i]);
      }
      sensor_.set_phase(psi);
      residuals_[k] = std::sqrt(sensor_.residual(frame, r_.data()));  // r_ = W (s - I(psi))
      rep.residuals = k + 1;
      if (discrepancy && residuals_[k] <= bound) {
        for (std::size_t j = 0; j < ns; ++j) phi[sup[j]] = psi[sup[j]];
        rep.status = NopeStatus::Discrepancy;
        break;
      }
      sensor_.adjoint_on_pupil(r_.data(), g);  // g = I'(psi)^* r; zero off the pupil
      if (!band_filters_.empty()) filter_band(static_cast<std::size_t>(k) % band_filters_.size());
      double omega = opt_.fixed_step;
      if (opt_.step == StepRule::SteepestDescent) {
        double num = 0;
        for (std::size_t j = 0; j < ns; ++j) num += double(g[sup[j]]) * g[sup[j]];
        const double den = sensor_.derivative(g, dg_.data());  // ||I'(psi) g||_W^2
        if (!std::isfinite(num) || !std::isfinite(den)) {
          rep.status = NopeStatus::NonFiniteStep;
          break;
        }
        if (!(den > 0)) {
          rep.status = NopeStatus::ZeroStep;
          break;
        }
        omega = num / den;
      }
      // phi_{k+1} = psi + omega g, written over phi_{k-1} (no longer needed), then swapped
      const T om = static_cast<T>(omega);
      double bad = 0;  // sum of (x - x): 0 while every x is finite, NaN otherwise
      for (std::size_t j = 0; j < ns; ++j) {
        const auto i = sup[j];
        prev[i] = psi[i] + om * g[i];
        bad += double(prev[i] - prev[i]);
      }
      if (!std::isfinite(om) || bad != 0.0) {
        // only phi_{k-1} was overwritten: the call ends with phi_k, intact
        rep.status = NopeStatus::NonFiniteStep;
        break;
      }
      std::swap(phi_, prev_);
      rep.iterations = k + 1;
      if (history) copy(phi_.data(), history + static_cast<std::size_t>(k) * nn_);
    }
    finish(out, /*store=*/true);
    return rep;
  }

 private:
  void copy(const T* from, T* to) const noexcept {
    if (from != to) std::copy(from, from + nn_, to);
  }
  void fill(T* to, T v) const noexcept { std::fill(to, to + nn_, v); }

  void finish(T* out, bool store) noexcept {
    copy(phi_.data(), out);
    if (store) {
      copy(phi_.data(), warm_.data());
      has_warm_ = true;
    }
  }

  // g <- support . F^-1(H_b F(g)) (the weight and 1/N^2 are folded into H_b)
  void filter_band(std::size_t b) noexcept {
    for (std::size_t i = 0; i < nn_; ++i) band_work_[i] = Complex(g_[i], 0);
    sensor_.fft().forward(band_work_.data());
    const T* h = band_filters_[b].data();
    for (std::size_t i = 0; i < nn_; ++i) band_work_[i] *= h[i];
    sensor_.fft().backward(band_work_.data());
    for (std::size_t i = 0; i < nn_; ++i) g_[i] = band_work_[i].real() * support_[i];
  }

  Sensor<T>& sensor_;
  NopeOptions opt_;
  int n_;
  std::size_t nn_;
  AlignedBuffer<T> phi_, prev_, psi_, r_, g_, dg_, warm_;
  std::vector<double> residuals_;
  std::vector<T> support_;
  bool has_warm_ = false;
  AlignedBuffer<Complex> band_work_;
  std::vector<AlignedBuffer<T>> band_filters_;
};

}  // namespace fwfs
