// fwfs/sensor.hpp -- the Fourier-type sensor model, its derivative and adjoint
// (docs/spec.md sections 1 and 3; paper eqs. i1, n3).
//
//   u = chi exp(-i phi),  A_c = T_c u,  T_c w = F^-1(M_c . F(w)),
//   I(phi)        = sum_c w_c |A_c|^2
//   I'(phi) h     = sum_c w_c 2 Re( conj(A_c) . T_c(-i h u) )
//   I'(phi)^* r   = sum_c w_c 2 Re( i conj(u) . T_c^*(A_c . W r) ),  T_c^* w = F^-1(conj(M_c) . F(w))
//
// F is the unnormalised DFT, F^-1 its inverse (numpy fft2 / ifft2); W the pixel
// weights (1 when none), so the adjoint is taken with respect to <a, b>_W = sum W a b
// on the detector and <a, b> = sum a b on the phase grid.
//
// Usage: set_phase(phi) computes u, F(u) and every A_c once (1 + n_c FFTs) and keeps
// them; intensity(), derivative() (1 + n_c FFTs) and adjoint() (n_c + 1 FFTs, channels
// summed in the frequency domain) then work at that phase. Every buffer and plan is
// made in the constructor: none of these calls allocates. A Sensor is not re-entrant
// (its scratch buffers are shared): use one per thread; its plans may be shared.
//
// A Sensor is also NOPE's phase-space forward model (the Model of nope.hpp): unknowns
// the phase on the n x n grid, support the pupil's pixels, set_point = set_phase,
// residual, adjoint_on_support and derivative below.
#pragma once

#include <Eigen/Core>

#include <algorithm>
#include <cmath>
#include <complex>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <memory>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

#include "fft.hpp"
#include "masks.hpp"
#include "reduce.hpp"

namespace fwfs {

namespace detail {
// Pointwise kernels on interleaved complex arrays (std::complex<T>[n] is T[2n] by the
// standard). Written with real arithmetic so that the compiler vectorises them; Eigen's
// conjugate-product expressions were 2-4x slower here.

/// acc (+)= w conj(m) b; acc is only read when accumulating
template <class T>
inline void conj_product(std::complex<T>* acc, const std::complex<T>* m, const std::complex<T>* b, T w,
                         bool accumulate, std::size_t n) noexcept {
  T* a = reinterpret_cast<T*>(acc);
  const T* x = reinterpret_cast<const T*>(m);
  const T* y = reinterpret_cast<const T*>(b);
  if (accumulate)
    for (std::size_t i = 0; i < n; ++i) {
      a[2 * i] += w * (x[2 * i] * y[2 * i] + x[2 * i + 1] * y[2 * i + 1]);
      a[2 * i + 1] += w * (x[2 * i] * y[2 * i + 1] - x[2 * i + 1] * y[2 * i]);
    }
  else
    for (std::size_t i = 0; i < n; ++i) {
      a[2 * i] = w * (x[2 * i] * y[2 * i] + x[2 * i + 1] * y[2 * i + 1]);
      a[2 * i + 1] = w * (x[2 * i] * y[2 * i + 1] - x[2 * i + 1] * y[2 * i]);
    }
}

/// out (+)= w Re(conj(a) b); with `norm`, returns sum W out^2 (W = pw, 1 when null).
/// out is only read when accumulating (it may hold anything, NaN included, otherwise).
/// Split over the pool's shares (null: here); `partials`: sum_blocks(n) doubles, the
/// norm's block sums (reduce.hpp: the same bits with any pool).
template <class T>
inline double real_conj_product(T* out, const std::complex<T>* a, const std::complex<T>* b, T w, bool accumulate,
                                bool norm, const T* pw, std::size_t n, const Pool* pool, double* partials) noexcept {
  const T* x = reinterpret_cast<const T*>(a);
  const T* y = reinterpret_cast<const T*>(b);
  if (!norm) {
    parallel_for(pool, n, kSumBlock, [&](std::size_t i0, std::size_t i1, int) {
      if (accumulate)
        for (std::size_t i = i0; i < i1; ++i) out[i] += w * (x[2 * i] * y[2 * i] + x[2 * i + 1] * y[2 * i + 1]);
      else
        for (std::size_t i = i0; i < i1; ++i) out[i] = w * (x[2 * i] * y[2 * i] + x[2 * i + 1] * y[2 * i + 1]);
    });
    return 0.0;
  }
  // the product and the weighted square sum, block by block (reduce.hpp)
  auto write = [&](std::size_t b0, std::size_t b1) {
    if (accumulate)
      for (std::size_t i = b0; i < b1; ++i) out[i] += w * (x[2 * i] * y[2 * i] + x[2 * i + 1] * y[2 * i + 1]);
    else
      for (std::size_t i = b0; i < b1; ++i) out[i] = w * (x[2 * i] * y[2 * i] + x[2 * i + 1] * y[2 * i + 1]);
  };
  // the squares and the block sums in T, as before the partial sums: in float32 a
  // derivative too large for the precision overflows to inf, and NOPE's step guard stops
  if (pw) return parallel_blocked_sum<T>(pool, n, partials, write, [&](std::size_t i) { return pw[i] * out[i] * out[i]; });
  return parallel_blocked_sum<T>(pool, n, partials, write, [&](std::size_t i) { return out[i] * out[i]; });
}

/// Phase magnitudes above which sincos() hands a block to std::sin and std::cos (its
/// reduction by pi/2 in three parts is exact to float rounding below this).
constexpr float kSincosReduceLimit = 8192.0f;

/// c = cos(x), s = sin(x) for n values, in one pass (float). The argument is reduced by
/// multiples q of pi/2 (q rounded to nearest, pi/2 in three parts whose products with q
/// are exact for |q| < 2^13, Cody and Waite), and both minimax polynomials on
/// [-pi/4, pi/4] (sin: degree 7, cos: degree 8; their coefficients fitted by
/// bench/sincos_coefficients.py) are evaluated once for the two results; the quadrant q mod 4 swaps and
/// negates them. Branch-free: the loop vectorises (SSE2 included). Error: about 1 ulp of
/// the result's scale (|err| <= 2.4e-7 measured in tests/cpp against double sin, cos).
/// Eigen's sin() and cos() reduce and evaluate twice, in 2x the time (13 against ~5 us for
/// a 74-pixel pupil's 4304 values). A block holding a value beyond kSincosReduceLimit
/// (or inf) goes to std::sin and std::cos; NaN gives NaN.
inline void sincos(const float* x, float* c, float* s, std::size_t n) noexcept {
  int beyond = 0;  // values beyond the reduction's range, inf included (NaN compares false: it gives NaN below)
  for (std::size_t i = 0; i < n; ++i) beyond += std::fabs(x[i]) > kSincosReduceLimit;
  if (beyond) {
    for (std::size_t i = 0; i < n; ++i) c[i] = std::cos(x[i]), s[i] = std::sin(x[i]);
    return;
  }
  for (std::size_t i = 0; i < n; ++i) {
    const float v = x[i];
    const float q = (v * 0.636619772367581343f + 12582912.0f) - 12582912.0f;  // nearest integer to 2 v / pi
    const std::int32_t qi = static_cast<std::int32_t>(q);
    float r = v - q * 1.5703125f;
    r = r - q * 4.837512969970703125e-4f;
    r = r - q * 7.54978995489188216e-8f;
    const float z = r * r;
    const float sp = ((-1.9515286840e-4f * z + 8.3321612328e-3f) * z - 1.6666655242e-1f) * z * r + r;
    const float cp = ((2.4438451874e-5f * z - 1.3887367677e-3f) * z + 4.1666645557e-2f) * z * z - 0.5f * z + 1.0f;
    // the quadrant's swap and signs on the bits (a select the compiler vectorises):
    // odd q swaps sin and cos; sin is negated in quadrants 2, 3, cos in 1, 2
    std::uint32_t bs, bc;
    std::memcpy(&bs, &sp, sizeof bs);
    std::memcpy(&bc, &cp, sizeof bc);
    const std::uint32_t odd = 0u - static_cast<std::uint32_t>(qi & 1);
    std::uint32_t so = (bs & ~odd) | (bc & odd), co = (bc & ~odd) | (bs & odd);
    so ^= static_cast<std::uint32_t>(qi & 2) << 30;
    co ^= static_cast<std::uint32_t>((qi + 1) & 2) << 30;
    std::memcpy(s + i, &so, sizeof so);
    std::memcpy(c + i, &co, sizeof co);
  }
}

/// The double version: Eigen's vectorised cos and sin.
inline void sincos(const double* x, double* c, double* s, std::size_t n) noexcept {
  using A = Eigen::Array<double, Eigen::Dynamic, 1>;
  const Eigen::Map<const A> xm(x, static_cast<Eigen::Index>(n));
  Eigen::Map<A>(c, static_cast<Eigen::Index>(n)) = xm.cos();
  Eigen::Map<A>(s, static_cast<Eigen::Index>(n)) = xm.sin();
}

/// real_conj_product(.., accumulate = false, norm = true, ..)'s norm alone: sum W v^2 for
/// v = w Re(conj(a) b), v not stored (a pass that only reads: it vectorises, no store
/// of n values). The same operations on each element and the same blocks: the same bits.
template <class T>
inline double real_conj_norm(const std::complex<T>* a, const std::complex<T>* b, T w, const T* pw, std::size_t n,
                             const Pool* pool, double* partials) noexcept {
  const T* x = reinterpret_cast<const T*>(a);
  const T* y = reinterpret_cast<const T*>(b);
  auto none = [](std::size_t, std::size_t) {};
  if (pw)
    return parallel_blocked_sum<T>(pool, n, partials, none, [&](std::size_t i) {
      const T v = w * (x[2 * i] * y[2 * i] + x[2 * i + 1] * y[2 * i + 1]);
      return pw[i] * v * v;
    });
  return parallel_blocked_sum<T>(pool, n, partials, none, [&](std::size_t i) {
    const T v = w * (x[2 * i] * y[2 * i] + x[2 * i + 1] * y[2 * i + 1]);
    return v * v;
  });
}

}  // namespace detail

template <class T>
class Sensor {
 public:
  using Real = T;
  using Complex = std::complex<T>;

  /// n: grid size; pupil: n*n real amplitude chi (row-major); masks: sampled channels in
  /// FFT order (fwfs::sample); pixel_weights: n*n weights W >= 0 or nullptr; pool: the
  /// threads every transform and pointwise pass is split over (it must outlive the
  /// sensor; null: the calling thread alone).
  Sensor(int n, const T* pupil, const MaskSet& masks, const T* pixel_weights = nullptr,
         const FftOptions& fft = {}, const Pool* pool = nullptr)
      : n_(check_n(n)),
        nn_(static_cast<std::size_t>(n) * n),
        pool_(pool),
        partials_(detail::sum_blocks(nn_)),
        fft_(n, n, fft, pool),
        pupil_(nn_),
        spectrum_(nn_),
        work_(nn_),
        acc_(nn_) {
    if (masks.n != n)
      throw std::invalid_argument("masks: sampled for N=" + std::to_string(masks.n) + ", the pupil is " +
                                  std::to_string(n) + " x " + std::to_string(n));
    if (masks.masks.empty() || masks.masks.size() != masks.weights.size())
      throw std::invalid_argument("masks: need at least one channel and one weight per channel");
    bool lit = false;
    for (std::size_t i = 0; i < nn_; ++i) {
      if (!std::isfinite(pupil[i])) throw std::invalid_argument("pupil: must be finite");
      pupil_[i] = pupil[i];
      lit = lit || pupil[i] != T(0);
    }
    if (!lit) throw std::invalid_argument("pupil: has no non-zero pixel");
    // u = chi exp(-i phi) is only computed on the pupil's support; elsewhere it stays 0.
    for (std::size_t i = 0; i < nn_; ++i)
      if (pupil_[i] != T(0)) support_.push_back(static_cast<Eigen::Index>(i));
    const auto ns = static_cast<Eigen::Index>(support_.size());
    support_phase_.resize(ns);
    support_cos_.resize(ns);
    support_sin_.resize(ns);
    u_ = AlignedBuffer<Complex>(support_.size());
    on_pupil_ = AlignedBuffer<Complex>(nn_);
    if (fft.prune) {
      int r0 = n, r1 = 0, c0 = n, c1 = 0;
      for (auto i : support_) {
        const int y = static_cast<int>(i / n), x = static_cast<int>(i % n);
        r0 = std::min(r0, y), r1 = std::max(r1, y + 1), c0 = std::min(c0, x), c1 = std::max(c1, x + 1);
      }
      pruned_ = std::make_unique<PrunedFft2<T>>(n, r0, r1, c0, c1, fft, pool);
    }
    if (pixel_weights) {
      weights_px_ = AlignedBuffer<T>(nn_);
      for (std::size_t i = 0; i < nn_; ++i) {
        if (!(std::isfinite(pixel_weights[i]) && pixel_weights[i] >= 0))
          throw std::invalid_argument("pixel_weights: must be finite and >= 0");
        weights_px_[i] = pixel_weights[i];
      }
    }
    // The 1/N^2 of F^-1 is folded into the stored masks, so FFTW's unnormalised
    // backward transform gives F^-1 exactly.
    const double scale = 1.0 / static_cast<double>(nn_);
    for (std::size_t c = 0; c < masks.masks.size(); ++c) {
      const auto& m = masks.masks[c];
      if (m.size() != nn_) throw std::invalid_argument("masks: channel " + std::to_string(c) + " has the wrong size");
      if (!std::isfinite(masks.weights[c])) throw std::invalid_argument("masks: weights must be finite");
      AlignedBuffer<Complex> buf(nn_);
      for (std::size_t i = 0; i < nn_; ++i) buf[i] = Complex(m[i] * scale);
      masks_.push_back(std::move(buf));
      channel_weights_.push_back(static_cast<T>(masks.weights[c]));
      fields_.emplace_back(nn_);
    }
    if (masks_.size() == 1) {
      adjoint_mask_ = AlignedBuffer<Complex>(nn_);
      for (std::size_t i = 0; i < nn_; ++i) adjoint_mask_[i] = channel_weights_[0] * std::conj(masks_[0][i]);
    }
  }

  int n() const noexcept { return n_; }
  int channels() const noexcept { return static_cast<int>(masks_.size()); }
  bool has_pixel_weights() const noexcept { return weights_px_.size() != 0; }
  const T* pupil() const noexcept { return pupil_.data(); }
  const T* pixel_weights() const noexcept { return weights_px_.data(); }
  /// Channel c's sampled mask as stored (n*n, FFT order, the 1/n^2 of F^-1 folded in) and
  /// its weight w_c: what a model evaluating the same optics its own way reads.
  const Complex* mask(int c) const noexcept { return masks_[static_cast<std::size_t>(c)].data(); }
  T channel_weight(int c) const noexcept { return channel_weights_[static_cast<std::size_t>(c)]; }
  /// The full-grid FFT plans (also usable by a solver on this sensor's grid).
  const Fft2<T>& fft() const noexcept { return fft_; }
  /// The pool the sensor's work is split over (null: none).
  const Pool* pool() const noexcept { return pool_; }
  /// FFTW's description of every plan of the sensor.
  std::string fft_description() const { return fft_.description() + (pruned_ ? pruned_->description() : ""); }
  /// True when one of the sensor's plans may allocate at execution (Fft2::may_allocate).
  bool fft_may_allocate() const { return fft_.may_allocate() || (pruned_ && pruned_->may_allocate()); }

  /// Sets the phase phi [rad] (n*n) at which the operators below are evaluated. Only
  /// the pupil's pixels of phi are read.
  void set_phase(const T* phi) noexcept {
    adjoint_input_ = false;
    // gather the pupil's phases, take cos and sin in one vectorised pass (detail::sincos); u is
    // kept on the support only, and scattered into the zeroed spectrum buffer
    detail::parallel_for(pool_, support_.size(), kGrain, [&](std::size_t j0, std::size_t j1, int) {
      const auto b = static_cast<Eigen::Index>(j0), len = static_cast<Eigen::Index>(j1 - j0);
      for (Eigen::Index j = b; j < b + len; ++j) support_phase_[j] = phi[support_[j]];
      detail::sincos(support_phase_.data() + b, support_cos_.data() + b, support_sin_.data() + b,
                     static_cast<std::size_t>(len));
      for (Eigen::Index j = b; j < b + len; ++j) {
        const auto i = support_[j];
        const T a = pupil_[i];
        u_[j] = Complex(a * support_cos_[j], -a * support_sin_[j]);
        on_pupil_[i] = u_[j];
      }
    });
    if (masks_.size() == 1) {  // A = F^-1(M . F(u)): the product fused into the forward transform
      forward_on_pupil(fields_[0].data(), masks_[0].data());
      fft_.backward(fields_[0].data());
      return;
    }
    forward_on_pupil(spectrum_.data());
    for (std::size_t c = 0; c < masks_.size(); ++c) {
      detail::parallel_for(pool_, nn_, kGrain, [&](std::size_t b, std::size_t e, int) {
        segment(fields_[c], b, e) = segment(masks_[c], b, e) * segment(spectrum_, b, e);
      });
      fft_.backward(fields_[c].data());
    }
  }

  /// I(phi) at the current phase into out (n*n).
  void intensity(T* out) const noexcept {
    auto o = rmap(out);
    o = channel_weights_[0] * cmap(fields_[0]).abs2();
    for (std::size_t c = 1; c < masks_.size(); ++c) o += channel_weights_[c] * cmap(fields_[c]).abs2();
  }

  /// Weighted residual of a frame s at the current phase: rw = W (s - I(phi)) into rw
  /// (n*n); returns ||s - I(phi)||_W^2 = sum W (s - I)^2. One pass per channel.
  double residual(const T* frame, T* rw) const noexcept {
    const std::size_t nc = masks_.size();
    const T* w = weights_px_.data();
    double rr = 0;
    for (std::size_t c = 0; c < nc; ++c) {
      const T* a = reinterpret_cast<const T*>(fields_[c].data());
      const T wc = channel_weights_[c];
      const T* base = c == 0 ? frame : rw;
      if (c + 1 < nc) {
        detail::parallel_for(pool_, nn_, kGrain, [&](std::size_t b, std::size_t e, int) {
          for (std::size_t i = b; i < e; ++i) rw[i] = base[i] - wc * (a[2 * i] * a[2 * i] + a[2 * i + 1] * a[2 * i + 1]);
        });
      } else {  // the last channel's pass, with the norm, block by block (reduce.hpp)
        auto write = [&](std::size_t b0, std::size_t b1) {
          for (std::size_t i = b0; i < b1; ++i) rw[i] = base[i] - wc * (a[2 * i] * a[2 * i] + a[2 * i + 1] * a[2 * i + 1]);
        };
        if (w)  // r into rw, the block's sum of (W r) r, then rw = W r
          rr = detail::parallel_blocked_sum(pool_, nn_, partials_.data(), write, [&](std::size_t i) {
            const T wr = w[i] * rw[i];
            const double term = double(wr) * rw[i];
            rw[i] = wr;  // rw[i] is read by this term alone: weighting it here is safe
            return term;
          });
        else
          rr = detail::parallel_blocked_sum(pool_, nn_, partials_.data(), write,
                                            [&](std::size_t i) { return double(rw[i]) * rw[i]; });
      }
    }
    return rr;
  }

  // ---- NOPE's fused iteration (nope.hpp, detail::has_fused_iteration) ----
  // The three calls of one steepest-descent iteration with their pointwise passes
  // merged: the adjoint's product A . W r is taken in the residual's pass, ||g||^2 and
  // the derivative's input -i g u in the adjoint's scatter. The same values as residual(),
  // adjoint_on_support() and derivative() (the same operations on each element) and
  // ||g||^2 in NOPE's own block order (reduce.hpp): the same bits, two to three passes
  // and pool barriers fewer per iteration.

  /// residual(frame, rw), and with one channel the adjoint's input A . rw kept for
  /// adjoint_fused() (until the next set_phase()).
  double residual_fused(const T* frame, T* rw) noexcept {
    if (masks_.size() != 1) {
      adjoint_input_ = false;
      return residual(frame, rw);
    }
    const T* a = reinterpret_cast<const T*>(fields_[0].data());
    T* wk = reinterpret_cast<T*>(work_.data());
    const T wc = channel_weights_[0];
    const T* w = weights_px_.data();
    auto write = [&](std::size_t b0, std::size_t b1) {
      for (std::size_t i = b0; i < b1; ++i) rw[i] = frame[i] - wc * (a[2 * i] * a[2 * i] + a[2 * i + 1] * a[2 * i + 1]);
    };
    // as residual()'s last pass, then the weighted residual times A into work_ (the
    // block is in L1), as adjoint_impl's product: segment(fields) * segment(rw)
    double rr;
    if (w)
      rr = detail::parallel_blocked_sum(
          pool_, nn_, partials_.data(),
          [&](std::size_t b0, std::size_t b1) { write(b0, b1); },
          [&](std::size_t i) {
            const T wr = w[i] * rw[i];
            const double term = double(wr) * rw[i];
            rw[i] = wr;
            wk[2 * i] = a[2 * i] * wr, wk[2 * i + 1] = a[2 * i + 1] * wr;
            return term;
          });
    else
      rr = detail::parallel_blocked_sum(
          pool_, nn_, partials_.data(),
          [&](std::size_t b0, std::size_t b1) {
            write(b0, b1);
            for (std::size_t i = b0; i < b1; ++i) wk[2 * i] = a[2 * i] * rw[i], wk[2 * i + 1] = a[2 * i + 1] * rw[i];
          },
          [&](std::size_t i) { return double(rw[i]) * rw[i]; });
    adjoint_input_ = true;
    return rr;
  }

  /// adjoint_on_support(rw, g) for the rw of the last residual_fused(); with `step`, also
  /// returns ||g||^2 over the support (sum of double(g_i)^2 in blocks of kSumBlock support
  /// pixels, reduce.hpp's order: NOPE's own sum, bit for bit) and keeps -i g u, the
  /// input of derivative_fused(); without, returns 0.
  double adjoint_fused(const T* rw, T* g, bool step) noexcept {
    if (adjoint_input_) {  // work_ = A . rw already
      fft_.forward_times(work_.data(), adjoint_mask_.data());
      adjoint_out_ = work_.data();
      if (pruned_)
        pruned_->backward_rows(adjoint_out_);
      else
        fft_.backward(adjoint_out_);
    } else {
      adjoint_impl(rw, false);
    }
    adjoint_input_ = false;
    if (!step) {
      scatter_adjoint(g);
      return 0.0;
    }
    // in real arithmetic on the interleaved parts (std::complex temporaries here were
    // spilled and reloaded whole: a failed store forwarding per pixel, 10 ns each)
    const T* acc = reinterpret_cast<const T*>(adjoint_out_);
    const T* u = reinterpret_cast<const T*>(u_.data());
    T* dir = reinterpret_cast<T*>(on_pupil_.data());
    const auto* sup = support_.data();
    return detail::parallel_blocked_sum(
        pool_, support_.size(), partials_.data(),
        [&](std::size_t j0, std::size_t j1) {
          for (std::size_t j = j0; j < j1; ++j) {
            const auto i = static_cast<std::size_t>(sup[j]);
            const T ur = u[2 * j], ui = u[2 * j + 1];
            const T gv = T(-2) * (ur * acc[2 * i + 1] - ui * acc[2 * i]);
            g[i] = gv;
            dir[2 * i] = gv * ui, dir[2 * i + 1] = -gv * ur;  // -i g u, as derivative()
          }
        },
        [&](std::size_t j) { return double(g[sup[j]]) * g[sup[j]]; });
  }

  /// ||I'(phi) g||_W^2, derivative(g, out)'s value, for the g of the last
  /// adjoint_fused(.., step = true). out (n*n) is scratch: with one channel I'g is not
  /// stored at all (NOPE needs its norm alone), with several it is left there.
  double derivative_fused(T* out) noexcept { return derivative_from_pupil(out, false); }

  /// Whether derivative_fused takes its product and norm inside the backward
  /// transform's last pass (a copy-out hook, fft.hpp CopyStore), where it can: one
  /// channel, no pool. On by default; off, the same value (bit for bit) from a pass of
  /// its own after the transform (an A/B switch for benchmarks and tests). Measured,
  /// the same hook for the residual after set_phase's backward (A, the residual, its
  /// norm and A . W r written in the copy-out) and for the adjoint's scatter gained
  /// nothing (README, "Fourth round"): they stay passes of their own.
  void set_transform_hooks(bool on) noexcept { hooks_ = on; }
  bool transform_hooks() const noexcept { return hooks_ && masks_.size() == 1 && !pool_; }

  /// I'(phi) h at the current phase into out (n*n); out may alias h. Only the pupil's
  /// pixels of h are read. Returns ||I'(phi) h||_W^2.
  double derivative(const T* h, T* out) noexcept {
    // acc = F(-i h u); -i (a + i b) = b - i a; off the pupil on_pupil_ is always 0
    detail::parallel_for(pool_, support_.size(), kGrain, [&](std::size_t j0, std::size_t j1, int) {
      for (std::size_t j = j0; j < j1; ++j) {
        const auto i = support_[j];
        on_pupil_[i] = Complex(h[i] * u_[j].imag(), -h[i] * u_[j].real());
      }
    });
    return derivative_from_pupil(out);
  }

 private:
  // derivative_fused's hook on the backward of T(-i g u) (the rows in order): the norm
  // of w Re(conj(A) b) alone, as real_conj_norm sums it (dst is not written)
  struct DerivativeNormStore {
    static constexpr bool kCopy = false;
    static constexpr bool kRowOrder = true;
    const Complex* base;  // the transformed array (work_)
    const T* a;           // A, interleaved
    const T* pw;          // pixel weights, or null
    T w;
    detail::RunningBlockedSum<T> sum;
    void operator()(Complex* dst, const Complex* src, std::ptrdiff_t stride, int count) noexcept {
      if (stride == 1)
        run(dst, reinterpret_cast<const T*>(src), std::integral_constant<std::ptrdiff_t, 2>{}, count);
      else
        run(dst, reinterpret_cast<const T*>(src), 2 * stride, count);
    }
    template <class S2>
    void run(Complex* dst, const T* y, S2 s2, int count) noexcept {  // element i at y[s2 (i - i0)]
      const auto i0 = static_cast<std::size_t>(dst - base);
      if (pw)
        sum.add(i0, i0 + static_cast<std::size_t>(count), [&](std::size_t i) {
          const auto k = static_cast<std::ptrdiff_t>(i - i0);
          const T v = w * (a[2 * i] * y[s2 * k] + a[2 * i + 1] * y[s2 * k + 1]);
          return pw[i] * v * v;
        });
      else
        sum.add(i0, i0 + static_cast<std::size_t>(count), [&](std::size_t i) {
          const auto k = static_cast<std::ptrdiff_t>(i - i0);
          const T v = w * (a[2 * i] * y[s2 * k] + a[2 * i + 1] * y[s2 * k + 1]);
          return v * v;
        });
    }
  };

  // derivative()'s transforms and product from on_pupil_ = -i h u
  // (store: out receives I'h; else, with one channel, only its norm is computed)
  double derivative_from_pupil(T* out, bool store = true) noexcept {
    const std::size_t nc = masks_.size();
    if (nc == 1)  // the mask product fused into the forward transform
      forward_on_pupil(work_.data(), masks_[0].data());
    else
      forward_on_pupil(acc_.data());
    if (!store && transform_hooks()) {  // the norm alone, in the backward's last copy-out
      DerivativeNormStore st{work_.data(), reinterpret_cast<const T*>(fields_[0].data()), weights_px_.data(),
                             T(2) * channel_weights_[0], detail::RunningBlockedSum<T>(nn_)};
      fft_.backward_store(work_.data(), st);
      return st.sum.total();
    }
    double norm2 = 0;
    for (std::size_t c = 0; c < nc; ++c) {
      if (nc > 1)
        detail::parallel_for(pool_, nn_, kGrain, [&](std::size_t b, std::size_t e, int) {
          segment(work_, b, e) = segment(masks_[c], b, e) * segment(acc_, b, e);
        });
      fft_.backward(work_.data());
      if (!store && nc == 1)
        return detail::real_conj_norm(fields_[0].data(), work_.data(), T(2) * channel_weights_[0], weights_px_.data(),
                                      nn_, pool_, partials_.data());
      // the last channel's pass also accumulates ||I'h||_W^2
      norm2 = detail::real_conj_product(out, fields_[c].data(), work_.data(), T(2) * channel_weights_[c], c > 0,
                                        c + 1 == nc, weights_px_.data(), nn_, pool_, partials_.data());
    }
    return norm2;
  }

 public:
  /// I'(phi)^* r at the current phase into out (n*n, zero off the pupil); out may alias r.
  void adjoint(const T* r, T* out) noexcept {
    adjoint_impl(r, has_pixel_weights());
    detail::parallel_for(pool_, nn_, kGrain, [&](std::size_t b, std::size_t e, int) {
      std::fill(out + b, out + e, T(0));  // off the pupil
    });
    scatter_adjoint(out);
  }

  /// I'(phi)^* applied to an already weighted residual rw = W r (see residual()),
  /// written on the pupil's pixels of out only (the others are left as they are).
  void adjoint_on_support(const T* rw, T* out) noexcept {
    adjoint_impl(rw, false);
    scatter_adjoint(out);
  }

  /// The pupil's pixels (row-major flat indices): the support of the phase.
  const std::vector<Eigen::Index>& support() const noexcept { return support_; }

  // ---- NOPE's model interface (nope.hpp): the phase on the grid is the unknown ----
  std::size_t unknowns() const noexcept { return nn_; }
  std::size_t data_size() const noexcept { return nn_; }
  void set_point(const T* phi) noexcept { set_phase(phi); }

  /// Convenience forms that set the phase first.
  void intensity(const T* phi, T* out) noexcept {
    set_phase(phi);
    intensity(out);
  }
  void derivative(const T* phi, const T* h, T* out) noexcept {
    set_phase(phi);
    derivative(h, out);
  }
  void adjoint(const T* phi, const T* r, T* out) noexcept {
    set_phase(phi);
    adjoint(r, out);
  }

 private:
  using CArr = Eigen::Array<Complex, Eigen::Dynamic, 1>;
  using RArr = Eigen::Array<T, Eigen::Dynamic, 1>;
  Eigen::Map<CArr, Eigen::Aligned16> cmap(AlignedBuffer<Complex>& b) noexcept {
    return {b.data(), static_cast<Eigen::Index>(nn_)};
  }
  Eigen::Map<const CArr, Eigen::Aligned16> cmap(const AlignedBuffer<Complex>& b) const noexcept {
    return {b.data(), static_cast<Eigen::Index>(nn_)};
  }
  Eigen::Map<RArr> rmap(T* p) const noexcept { return {p, static_cast<Eigen::Index>(nn_)}; }
  Eigen::Map<const RArr> rmap(const T* p) const noexcept { return {p, static_cast<Eigen::Index>(nn_)}; }
  // elements [b, e) of a buffer, for a share's part of a pointwise pass
  static Eigen::Map<CArr> segment(AlignedBuffer<Complex>& x, std::size_t b, std::size_t e) noexcept {
    return {x.data() + b, static_cast<Eigen::Index>(e - b)};
  }
  static Eigen::Map<const CArr> segment(const AlignedBuffer<Complex>& x, std::size_t b, std::size_t e) noexcept {
    return {x.data() + b, static_cast<Eigen::Index>(e - b)};
  }
  static Eigen::Map<const RArr> segment(const T* x, std::size_t b, std::size_t e) noexcept {
    return {x + b, static_cast<Eigen::Index>(e - b)};
  }
  // elements per block of the split pointwise passes (shares take whole blocks: the
  // norms' block sums of reduce.hpp, and no cache line written by two shares)
  static constexpr std::size_t kGrain = detail::kSumBlock;

  // acc = sum_c w_c conj(M_c) F(A_c . (W) r), then acc = F^-1(acc)
  // (the result is left in adjoint_out_: acc_, or work_ with one channel)
  void adjoint_impl(const T* r, bool apply_weights) noexcept {
    // work = A_c . (W) r, split over the pool
    auto weighted = [&](std::size_t c) {
      detail::parallel_for(pool_, nn_, kGrain, [&](std::size_t b, std::size_t e, int) {
        if (apply_weights)
          segment(work_, b, e) = segment(fields_[c], b, e) * (segment(r, b, e) * segment(weights_px_.data(), b, e));
        else
          segment(work_, b, e) = segment(fields_[c], b, e) * segment(r, b, e);
      });
    };
    if (masks_.size() == 1) {  // the product with w conj(M) fused into the forward transform
      weighted(0);
      fft_.forward_times(work_.data(), adjoint_mask_.data());
      adjoint_out_ = work_.data();
    } else {
      adjoint_out_ = acc_.data();
    }
    for (std::size_t c = 0; masks_.size() > 1 && c < masks_.size(); ++c) {
      weighted(c);
      fft_.forward(work_.data());
      detail::parallel_for(pool_, nn_, kGrain, [&](std::size_t b, std::size_t e, int) {
        detail::conj_product(acc_.data() + b, masks_[c].data() + b, work_.data() + b, channel_weights_[c], c > 0,
                             e - b);
      });
    }
    if (pruned_)
      pruned_->backward_rows(adjoint_out_);  // only the pupil's rows are read afterwards
    else
      fft_.backward(adjoint_out_);
  }

  // out = F(on_pupil_), times mul elementwise when given
  void forward_on_pupil(Complex* out, const Complex* mul = nullptr) const noexcept {
    if (pruned_)
      pruned_->forward(on_pupil_.data(), out, mul);
    else if (mul)
      fft_.forward_times(on_pupil_.data(), out, mul);
    else
      fft_.forward(on_pupil_.data(), out);
  }

  // out = 2 Re(i conj(u) z) = -2 Im(conj(u) z) on the pupil, z = adjoint_impl's result
  void scatter_adjoint(T* out) const noexcept {
    const Complex* acc = adjoint_out_;
    detail::parallel_for(pool_, support_.size(), kGrain, [&](std::size_t j0, std::size_t j1, int) {
      for (std::size_t j = j0; j < j1; ++j) {
        const auto i = support_[j];
        const Complex z = acc[i], u = u_[j];
        out[i] = T(-2) * (u.real() * z.imag() - u.imag() * z.real());
      }
    });
  }

  static int check_n(int n) {
    if (n < 2) throw std::invalid_argument("N: must be >= 2, got " + std::to_string(n));
    return n;
  }

  int n_;
  std::size_t nn_;
  const Pool* pool_;
  mutable AlignedBuffer<double> partials_;  // the norms' block sums (reduce.hpp)
  Fft2<T> fft_;
  AlignedBuffer<T> pupil_;
  AlignedBuffer<T> weights_px_;
  std::vector<AlignedBuffer<Complex>> masks_;
  std::vector<T> channel_weights_;
  std::vector<AlignedBuffer<Complex>> fields_;  // A_c at the current phase
  AlignedBuffer<Complex> spectrum_, work_, acc_;
  AlignedBuffer<Complex> adjoint_mask_;  // one channel: w conj(M), the adjoint's fused product
  Complex* adjoint_out_ = nullptr;       // where adjoint_impl left F^-1(...): acc_ or work_
  bool adjoint_input_ = false;           // work_ holds A . rw from residual_fused()
  AlignedBuffer<Complex> u_;         // chi exp(-i phi) on the support (compact)
  AlignedBuffer<Complex> on_pupil_;  // FFT input; zero off the pupil, always
  std::unique_ptr<PrunedFft2<T>> pruned_;  // null when FftOptions::prune is off
  std::vector<Eigen::Index> support_;  // pixels where the pupil is non-zero
  bool hooks_ = true;                  // set_transform_hooks
  RArr support_phase_, support_cos_, support_sin_;
};

}  // namespace fwfs
