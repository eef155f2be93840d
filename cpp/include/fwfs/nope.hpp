// fwfs/nope.hpp -- NOPE, the non-linear reconstructor: non-linear Landweber iteration
// with Nesterov acceleration and a steepest-descent step (paper eq. n2, docs/spec.md section 4),
// written once for any forward model F.
//
// Start x_0 = x_{-1} (flat, a given start, or the previous call's result). For
// k = 0, 1, ...:
//     psi_k   = x_k + (k-1)/(k+alpha-1) (x_k - x_{k-1})              alpha >= 3
//     r_k     = s - F(psi_k)
//     g_k     = F'(psi_k)^* W r_k          (band variant: g_k <- w_b P_b g_k, b = k mod B)
//     omega_k = ||g_k||^2 / ||F'(psi_k) g_k||_W^2                   (or a fixed step)
//     x_k+1   = psi_k + omega_k g_k
// Norms on the data are weighted by the model's pixel weights W. Stopping: a fixed
// count, or the discrepancy principle ||r_k||_W <= tau delta (tau > 1) with the count as
// a cap; then psi_k, the point whose residual met the bound, is returned.
//
// The model (docs/spec.md section 4, "NOPE over any forward model"). Nope<Model> needs:
//     using Real = T;                                     // float or double
//     std::size_t unknowns() const;                       // length of x
//     std::size_t data_size() const;                      // length of a frame s
//     const std::vector<Eigen::Index>& support() const;   // entries of x that are updated
//     void set_point(const T* x);                         // evaluate F, F' at x from now on
//     double residual(const T* s, T* rw);                 // rw = W (s - F(x)); returns ||s - F(x)||_W^2
//     void adjoint_on_support(const T* rw, T* g);         // g = F'(x)^* rw on the support (rest untouched)
//     double derivative(const T* h, T* out);              // out = F'(x) h; returns ||F'(x) h||_W^2
// Optionally (detail::has_fused_iteration; Sensor<T> has them) the same three steps with
// their pointwise passes merged, taken when no bands are set:
//     double residual_fused(const T* s, T* rw);          // residual(), and the adjoint's input kept
//     double adjoint_fused(const T* rw, T* g, bool step); // adjoint_on_support(); with step, returns
//                                                         // ||g||^2 (NOPE's block order) and keeps -i g u
//     double derivative_fused(T* scratch);                // ||F'(x) g||_W^2 for that g
// They must give the same bits as the plain calls (tests/cpp checks the sensor's).
// Only the support's entries of x and h are read by the model. A model may fold a
// quadratic prior into the three terms (its residual rows, its gradient, its curvature):
// the iteration is then the regularised one, unchanged. Models in the core: the
// phase-space sensor model Sensor<T> (sensor.hpp; unknowns: the phase on the N x N grid,
// support: the pupil's pixels) and the command-space oversampled model
// CommandModel<T> (command_model.hpp; unknowns: the mirror commands). The band variant
// needs a phase on a grid: a model with fft() (an Fft2 of its grid), i.e. Sensor<T>.
//
// Guards: a non-finite frame ends the call before any iteration; a zero or non-finite
// step denominator, a non-finite step or a non-finite new iterate ends it with the
// last finite iterate. The result is always finite and the warm-start state is only
// replaced by a finite result.
//
// Cost per iteration: one set_point, residual, adjoint and derivative of the model (for
// the sensor model 3 + 3 n_c FFTs), plus 2 FFTs with bands. No allocation in
// reconstruct().
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include <Eigen/Core>

#include "fft.hpp"
#include "reduce.hpp"

namespace fwfs {

/// The most iterations a NOPE call may be asked for (a real-time call runs a few tens):
/// bounds the buffers made at construction.
constexpr int kMaxNopeIterations = 100000;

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

/// Per-call report. residual_norms points to `residuals` values ||s - F(psi_k)||_W, one
/// per evaluated residual, held by the solver until its next call.
struct NopeReport {
  int iterations = 0;  ///< updates applied
  int residuals = 0;   ///< residual norms evaluated (iterations, +1 when a guard or the discrepancy stopped)
  NopeStatus status = NopeStatus::Completed;
  const double* residual_norms = nullptr;
};

namespace detail {
/// Does the model carry an FFT of its phase grid (needed by the band variant)?
template <class M, class = void>
struct has_grid_fft : std::false_type {};
template <class M>
struct has_grid_fft<M, std::void_t<decltype(std::declval<const M&>().fft())>> : std::true_type {};
/// Does the model carry a pool its work is split over (NOPE's own passes then use it)?
template <class M, class = void>
struct has_pool : std::false_type {};
template <class M>
struct has_pool<M, std::void_t<decltype(std::declval<const M&>().pool())>> : std::true_type {};
/// Does the model fuse the passes of one iteration (Sensor<T>: residual_fused,
/// adjoint_fused, derivative_fused; see sensor.hpp)?
template <class M, class = void>
struct has_fused_iteration : std::false_type {};
template <class M>
struct has_fused_iteration<
    M, std::void_t<decltype(std::declval<M&>().residual_fused(nullptr, nullptr)),
                   decltype(std::declval<M&>().adjoint_fused(nullptr, nullptr, true)),
                   decltype(std::declval<M&>().derivative_fused(nullptr))>> : std::true_type {};
template <class M>
const Pool* pool_of(const M& m) noexcept {
  if constexpr (has_pool<M>::value)
    return m.pool();
  else
    return nullptr;
}
}  // namespace detail

template <class Model>
class Nope {
 public:
  using T = typename Model::Real;
  using Complex = std::complex<T>;

  /// The model is used (not copied) and must outlive the solver.
  Nope(Model& model, NopeOptions opt = {})
      : model_(model),
        opt_(std::move(opt)),
        nx_(model.unknowns()),
        nd_(model.data_size()),
        phi_(nx_),
        prev_(nx_),
        psi_(nx_),
        g_(nx_),
        warm_(nx_),
        r_(nd_),
        dg_(nd_),
        residuals_(static_cast<std::size_t>(std::clamp(opt_.iterations, 0, kMaxNopeIterations)), 0.0),
        pool_(detail::pool_of(model)),
        partials_(detail::sum_blocks(model.support().size())),
        frame_partials_(detail::sum_blocks(nd_)) {
    if (opt_.iterations < 1 || opt_.iterations > kMaxNopeIterations)
      throw std::invalid_argument("iterations: must be in [1, " + std::to_string(kMaxNopeIterations) + "], got " +
                                  std::to_string(opt_.iterations));
    if (!(opt_.alpha >= 3.0) || !std::isfinite(opt_.alpha))
      throw std::invalid_argument("alpha: must be finite and >= 3, got " + std::to_string(opt_.alpha));
    if (opt_.step == StepRule::Fixed && !(std::isfinite(opt_.fixed_step) && opt_.fixed_step > 0))
      throw std::invalid_argument("fixed_step: must be finite and > 0");
    if (opt_.tau != 0.0 && !(std::isfinite(opt_.tau) && opt_.tau > 1.0))
      throw std::invalid_argument("tau: the discrepancy principle needs tau > 1, got " + std::to_string(opt_.tau));
    if (opt_.tau != 0.0 && !(std::isfinite(opt_.delta) && opt_.delta >= 0.0))
      throw std::invalid_argument("delta: the noise level must be finite and >= 0");
    for (auto i : model.support())
      if (i < 0 || static_cast<std::size_t>(i) >= nx_)
        throw std::invalid_argument("model: its support has an index outside its unknowns");
    if (!opt_.bands.empty()) {
      if constexpr (detail::has_grid_fft<Model>::value) {
        if (model.fft().rows() * static_cast<std::size_t>(model.fft().cols()) != nx_)
          throw std::invalid_argument("bands: the model's FFT grid does not hold its unknowns");
        band_work_ = AlignedBuffer<Complex>(nx_);
        for (std::size_t b = 0; b < opt_.bands.size(); ++b) {
          const auto& band = opt_.bands[b];
          if (band.filter.size() != nx_)
            throw std::invalid_argument("bands: band " + std::to_string(b) + " filter must have N*N values");
          if (!std::isfinite(band.weight)) throw std::invalid_argument("bands: weights must be finite");
          AlignedBuffer<T> f(nx_);
          for (std::size_t i = 0; i < nx_; ++i) {
            if (!std::isfinite(band.filter[i])) throw std::invalid_argument("bands: filters must be finite");
            f[i] = static_cast<T>(band.filter[i] * band.weight / static_cast<double>(nx_));
          }
          band_filters_.push_back(std::move(f));
        }
      } else {
        throw std::invalid_argument("bands: the frequency-dependent variant needs a model of the phase on a grid");
      }
    }
  }

  const NopeOptions& options() const noexcept { return opt_; }
  const Model& model() const noexcept { return model_; }
  bool has_warm_state() const noexcept { return has_warm_; }
  /// Forgets the warm-start state: the next call starts flat (or from x0).
  void reset() noexcept { has_warm_ = false; }

  /// Reconstructs the unknowns (for the sensor model: the phase [rad]) from a frame s
  /// (data_size(), model units: background subtracted and scaled to the model's flux).
  /// x0 (unknowns()) overrides the start; else the warm state when warm_start is set,
  /// else 0. Writes the result to out (unknowns(); may alias x0); `history`, when given,
  /// receives iteration k's iterate x_{k+1} at history + k*unknowns() (iterations *
  /// unknowns() values).
  NopeReport reconstruct(const T* frame, const T* x0, T* out, T* history = nullptr) noexcept {
    NopeReport rep;
    rep.residual_norms = residuals_.data();
    // the start, in phi and prev, split over the model's pool as its passes are (each share
    // writes the part of the arrays it works on afterwards: no cache line crosses cores)
    {
      const T* from = x0 ? x0 : (opt_.warm_start && has_warm_) ? warm_.data() : nullptr;
      T *phi = phi_.data(), *prev = prev_.data();
      detail::parallel_for(pool_, nx_, detail::kSumBlock, [&](std::size_t b, std::size_t e, int) {
        if (from)
          std::copy(from + b, from + e, phi + b);
        else
          std::fill(phi + b, phi + e, T(0));
        std::copy(phi + b, phi + e, prev + b);
      });
    }
    // sum of (v - v) over the frame: 0 while every v is finite, NaN otherwise (inf - inf
    // is NaN); in independent partial sums, so the check vectorises (one test per value
    // with an early exit did not: ~20 us of a 3-iteration call at N = 160)
    if (detail::parallel_blocked_sum<T>(
            pool_, nd_, frame_partials_.data(), [](std::size_t, std::size_t) {},
            [&](std::size_t i) { return frame[i] - frame[i]; }) != 0.0) {
      rep.status = NopeStatus::NonFiniteFrame;
      finish(out, /*store=*/false);
      return rep;
    }
    const bool discrepancy = opt_.tau > 0.0;
    const double bound = opt_.tau * opt_.delta;
    const auto& sup = model_.support();  // the unknowns the iteration updates
    const std::size_t ns = sup.size();
    // With a model that fuses an iteration's passes and no bands (which filter g between
    // the adjoint and the step), the residual, adjoint, ||g||^2 and derivative take the
    // fused calls, and the next iteration's psi is written in the update's pass: the same
    // values, bit for bit, in fewer passes (and pool barriers) per iteration.
    constexpr bool fusable = detail::has_fused_iteration<Model>::value;
    const bool fused = fusable && band_filters_.empty();
    const bool sd = opt_.step == StepRule::SteepestDescent;
    bool psi_ready = false;  // psi_ holds psi_k (written by the previous update's pass)
    // beta_k, and psi = phi + beta (phi - prev) at pixel i: written once, used by both passes
    const auto beta_of = [&](int k) { return static_cast<T>((k - 1.0) / (k + opt_.alpha - 1.0)); };
    const auto extrapolate = [](T* psi, const T* phi, const T* prev, T beta, Eigen::Index i) {
      psi[i] = phi[i] + beta * (phi[i] - prev[i]);
    };
    for (int k = 0; k < opt_.iterations; ++k) {
      const T beta = beta_of(k);
      T *phi = phi_.data(), *prev = prev_.data(), *psi = psi_.data(), *g = g_.data();
      if (!psi_ready)
        detail::parallel_for(pool_, ns, detail::kSumBlock, [&](std::size_t j0, std::size_t j1, int) {
          for (std::size_t j = j0; j < j1; ++j) extrapolate(psi, phi, prev, beta, sup[j]);
        });
      psi_ready = false;
      model_.set_point(psi);
      double rr;  // r_ = W (s - F(psi)), rr = ||s - F(psi)||_W^2
      if constexpr (fusable)
        rr = fused ? model_.residual_fused(frame, r_.data()) : model_.residual(frame, r_.data());
      else
        rr = model_.residual(frame, r_.data());
      residuals_[k] = std::sqrt(rr);
      rep.residuals = k + 1;
      if (discrepancy && residuals_[k] <= bound) {
        for (std::size_t j = 0; j < ns; ++j) phi[sup[j]] = psi[sup[j]];
        rep.status = NopeStatus::Discrepancy;
        break;
      }
      double gg = 0;  // ||g||^2 from the fused adjoint
      if constexpr (fusable) {
        if (fused)
          gg = model_.adjoint_fused(r_.data(), g, sd);
        else
          model_.adjoint_on_support(r_.data(), g);
      } else {
        model_.adjoint_on_support(r_.data(), g);  // g = F'(psi)^* r on the support
      }
      if constexpr (detail::has_grid_fft<Model>::value)
        if (!band_filters_.empty()) filter_band(static_cast<std::size_t>(k) % band_filters_.size());
      double omega = opt_.fixed_step;
      if (sd) {
        // ||g||^2 in blocks (reduce.hpp: the same bits with any pool)
        double num = gg, den;
        if (!fused)
          num = detail::parallel_blocked_sum(
              pool_, ns, partials_.data(), [](std::size_t, std::size_t) {},
              [&](std::size_t j) { return double(g[sup[j]]) * g[sup[j]]; });
        if constexpr (fusable)
          den = fused ? model_.derivative_fused(dg_.data()) : model_.derivative(g, dg_.data());
        else
          den = model_.derivative(g, dg_.data());  // ||F'(psi) g||_W^2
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
      // x_{k+1} = psi + omega g, written over x_{k-1} (no longer needed), then swapped
      const T om = static_cast<T>(omega);
      // the next psi = x_{k+1} + beta_{k+1} (x_{k+1} - x_k) in the same pass (fused)
      const bool next = fused && k + 1 < opt_.iterations;
      const T beta1 = beta_of(k + 1);
      // sum of (v - v): 0 while every v is finite, NaN otherwise
      const double bad = detail::parallel_blocked_sum(
          pool_, ns, partials_.data(),
          [&](std::size_t j0, std::size_t j1) {
            for (std::size_t j = j0; j < j1; ++j) prev[sup[j]] = psi[sup[j]] + om * g[sup[j]];
            if (next)  // x_{k+1} is in prev, x_k in phi
              for (std::size_t j = j0; j < j1; ++j) extrapolate(psi, prev, phi, beta1, sup[j]);
          },
          [&](std::size_t j) {
            const T v = prev[sup[j]];
            return v - v;
          });
      if (!std::isfinite(om) || bad != 0.0) {
        // only x_{k-1} was overwritten: the call ends with x_k, intact
        rep.status = NopeStatus::NonFiniteStep;
        break;
      }
      std::swap(phi_, prev_);
      psi_ready = next;
      rep.iterations = k + 1;
      if (history) copy(phi_.data(), history + static_cast<std::size_t>(k) * nx_);
    }
    finish(out, /*store=*/true);
    return rep;
  }

 private:
  void copy(const T* from, T* to) const noexcept {
    if (from != to) std::copy(from, from + nx_, to);
  }

  // out = the result, and the warm state (read by the next call only with warm_start),
  // split over the pool as the start
  void finish(T* out, bool store) noexcept {
    const T* phi = phi_.data();
    T* warm = store && opt_.warm_start ? warm_.data() : nullptr;
    if (phi != out || warm)
      detail::parallel_for(pool_, nx_, detail::kSumBlock, [&](std::size_t b, std::size_t e, int) {
        if (phi != out) std::copy(phi + b, phi + e, out + b);
        if (warm) std::copy(phi + b, phi + e, warm + b);
      });
    if (store) has_warm_ = true;
  }

  // g <- support . F^-1(H_b F(g)) (the weight and 1/N^2 are folded into H_b)
  void filter_band(std::size_t b) noexcept {
    if constexpr (detail::has_grid_fft<Model>::value) {
      for (std::size_t i = 0; i < nx_; ++i) band_work_[i] = Complex(g_[i], 0);
      model_.fft().forward(band_work_.data());
      const T* h = band_filters_[b].data();
      for (std::size_t i = 0; i < nx_; ++i) band_work_[i] *= h[i];
      model_.fft().backward(band_work_.data());
      // the update lives on the support: off it g stays as it was (0 from the model)
      for (auto i : model_.support()) g_[i] = band_work_[i].real();
    }
  }

  Model& model_;
  NopeOptions opt_;
  std::size_t nx_, nd_;
  AlignedBuffer<T> phi_, prev_, psi_, g_, warm_, r_, dg_;
  std::vector<double> residuals_;
  bool has_warm_ = false;
  const Pool* pool_;                 // the model's pool (null: none)
  AlignedBuffer<double> partials_;   // block sums over the support (reduce.hpp)
  AlignedBuffer<double> frame_partials_;  // block sums over the frame (its finiteness check)
  AlignedBuffer<Complex> band_work_;
  std::vector<AlignedBuffer<T>> band_filters_;
};

}  // namespace fwfs
