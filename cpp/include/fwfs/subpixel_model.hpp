// fwfs/subpixel_model.hpp -- the sub-pixel phase model in command space (docs/spec.md
// section 4.12), real-time form: the optics on the detector grid (every transform n x n,
// the detector model's size), the mirror's phase at the m x m fine points of each
// detector pixel. With u = chi_m exp(-i H_m c) on the fine points (chi_m the fine pupil,
// H_m the mirror's influence on its pixels) and u_q (q = a m + b) its samples at the fine
// point (a, b) of every pixel, offset delta_q = ((a + 1/2)/m - 1/2, (b + 1/2)/m - 1/2)
// pixel from the pixel's centre:
//     U(k)      = m^-2 sum_q exp(-2 pi i k . delta_q / n) F(u_q)(k)
//                 (the fine field's exact spectrum on the detector's focal grid)
//     A_c       = F^-1(M_c . U),   F(c) = sum_c w_c |A_c|^2
//     F'(c) h   = sum_c 2 w_c Re(conj(A_c) F^-1(M_c . dU)),  du = -i u (H_m h)
//     F'(c)^* r = H_m^T 2 Im(u conj(E)),
//                 E_q = m^-2 F^-1(exp(+2 pi i k . delta_q / n) sum_c conj(M_c) F(w_c r A_c))
// with the optional Laplacian prior of command_prior.hpp (mu from the fine mirror's
// trace(H_m^T H_m), as fine2's). Per NOPE iteration: m^2 + n_c transforms for the set
// point, as many for the derivative, n_c + m^2 for the adjoint (the forward transforms
// of the pupil-supported u_q pruned to the pupil box's columns, the adjoint's inverse
// ones to its rows), all n x n: the 2-D path, for any masks.
// Separable path (one channel whose mask is separable, M(ky, kx) = a(ky) b(kx), as the
// pyramid's; checked on the stored mask to rounding, separable.hpp; separable() says
// which path runs): the ramps are separable too, and sum_q ramp_q F(u_q) is the fine
// field's f = m n point spectrum at the detector grid's frequencies, times
// t(fy) t(fx) / m^2 with t(f) = exp(-2 pi i f c / n), c = (1 - m) / (2 m) (the fine point
// y sits at y / m + c pixel). With P(k) = (k < (n + 1) / 2 ? k : k + f - n) the place of
// the frequency k in an f-point transform and G = F_f(u) the fine field's f x f spectrum,
//     M . U = c_y(ky) c_x(kx) G(P(ky), P(kx)),   c_x = t b,  c_y = t a / m^2,
// and the optics' field A = F_n^-1 (M . U) runs as 1-D passes, the x ones first:
//     x: an f-point transform along each of the fine pupil box's R rows, kept at the n
//        places P(kx) times c_x (one product pass), an n-point inverse along the same rows,
//        written into those rows of an f x n array (its other rows zero once and for all);
//     y: an f-point transform down each of its n columns, kept at the rows P(ky) times
//        c_y, an n-point inverse down the columns;
// the adjoint the exact transpose in reverse (y: n-point forward, times conj(c_y) into the
// rows P(ky) of a zero f x n array, f-point inverse, the box's rows kept; x: n-point
// forward, times conj(c_x) into the places P(kx) of zero rows of f, f-point inverse,
// read at the pupil's pixels). Per application R (f + n) + n (f + n) points of 1-D
// transforms (the 2-D path: m^2 (box columns + n) n + 2 n^2); the mirror's phase, its
// sine and cosine (vectorised) and the field written straight into the x pass's input,
// the frame's |A|^2 and the residual in one pass.
// Equal to fwfs_rt.reconstructors.subpixel (the NumPy reference) to rounding on both
// paths (tests/test_subpixel.py). Every buffer and plan is made at construction; no
// call below allocates.
#pragma once

#include <Eigen/Core>
#include <Eigen/Sparse>

#include <algorithm>
#include <cmath>
#include <complex>
#include <cstddef>
#include <memory>
#include <mutex>
#include <numeric>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include "command_prior.hpp"
#include "fft.hpp"
#include "mirror.hpp"
#include "reduce.hpp"
#include "sensor.hpp"
#include "separable.hpp"

namespace fwfs {

template <class T>
class SubpixelModel {
 public:
  using Real = T;
  using Complex = std::complex<T>;

  /// mirror: the Fried mirror on the fine grid (m n x m n; its pupil the fine pupil's
  /// pixels); sensor: the detector-grid optics (its masks and channel weights; n x n);
  /// m: fine points per pixel side; fine_pupil: the fine grid's amplitude chi_m (m n x
  /// m n, row-major; > 0 exactly on the mirror's pupil pixels); prior: relative weight of
  /// the Laplacian prior (0: none). The mirror and sensor are used, not copied, and
  /// must outlive the model. Throws std::invalid_argument naming a bad argument.
  SubpixelModel(const FriedDM<T>& mirror, const Sensor<T>& sensor, int m, const T* fine_pupil, double prior = 0.0,
                const FftOptions& fft = estimate_options())
      : n_(sensor.n()),
        m_(check_m(m)),
        na_(static_cast<std::size_t>(mirror.actuators())),
        nc_(sensor.channels()),
        sensor_(sensor),
        prior_(mirror, (check(mirror, sensor, m, fine_pupil, prior), prior)),
        fft_(sensor.n(), sensor.n(), fft) {
    const int fine = m_ * n_;
    const std::size_t nn = static_cast<std::size_t>(n_) * n_;
    const int q2 = m_ * m_;
    // the fine pupil's pixels: their polyphase part q, detector pixel d, amplitude
    const auto& pix = mirror.pupil_pixels();
    int r0 = n_, r1 = 0, c0 = n_, c1 = 0;
    for (auto p : pix) {
      const int y = static_cast<int>(p / fine), x = static_cast<int>(p % fine);
      const T chi = fine_pupil[p];
      if (!(std::isfinite(chi) && chi > 0))
        throw std::invalid_argument("fine_pupil: must be finite and > 0 on the mirror's pupil pixels");
      pix_q_.push_back((y % m_) * m_ + x % m_);
      pix_d_.push_back(static_cast<std::size_t>(y / m_) * n_ + x / m_);
      chi_.push_back(chi);
      r0 = std::min(r0, y / m_), r1 = std::max(r1, y / m_ + 1);
      c0 = std::min(c0, x / m_), c1 = std::max(c1, x / m_ + 1);
    }
    std::size_t on = 0;
    for (std::size_t i = 0; i < static_cast<std::size_t>(fine) * fine; ++i) on += fine_pupil[i] != T(0);
    if (on != pix.size()) throw std::invalid_argument("fine_pupil: must be non-zero exactly on the mirror's pupil");
    pruned_ = std::make_unique<PrunedFft2<T>>(n_, r0, r1, c0, c1, fft);
    // the pupil pixels of each fine point q, in pupil order: q_pix_[q_start_[q] ..
    // q_start_[q + 1]) (the adjoint visits each q's pixels only)
    q_start_.assign(static_cast<std::size_t>(q2) + 1, 0);
    for (int q = 0; q < q2; ++q) {
      for (std::size_t j = 0; j < pix_q_.size(); ++j)
        if (pix_q_[j] == q) q_pix_.push_back(static_cast<int>(j));
      q_start_[static_cast<std::size_t>(q) + 1] = static_cast<int>(q_pix_.size());
    }
    // compact influence rows (pixel -> actuators) and columns (actuator -> pixels)
    inf_ = detail::CompactInfluence<T>(mirror.influence(), pix, na_);
    // the ramps with m^-2 folded in, and their conjugates for the adjoint
    for (int q = 0; q < q2; ++q) {
      ramp_.emplace_back(nn);
      aramp_.emplace_back(nn);
      fields_.emplace_back(nn);  // zero off the pupil, always
    }
    for (int ch = 0; ch < nc_; ++ch) A_.emplace_back(nn);
    const double pi = 3.14159265358979323846;
    for (int a = 0; a < m_; ++a)
      for (int b = 0; b < m_; ++b) {
        const double dy = (a + 0.5) / m_ - 0.5, dx = (b + 0.5) / m_ - 0.5;
        const std::size_t q = static_cast<std::size_t>(a * m_ + b);
        Complex* rq = ramp_[q].data();
        Complex* aq = aramp_[q].data();
        for (int ky = 0; ky < n_; ++ky)
          for (int kx = 0; kx < n_; ++kx) {
            const double fy = ky < (n_ + 1) / 2 ? ky : ky - n_, fx = kx < (n_ + 1) / 2 ? kx : kx - n_;
            const double t = -2 * pi * (fy * dy + fx * dx) / n_;
            const std::size_t i = static_cast<std::size_t>(ky) * n_ + kx;
            rq[i] = Complex(static_cast<T>(std::cos(t) / q2), static_cast<T>(std::sin(t) / q2));
            aq[i] = Complex(static_cast<T>(std::cos(t) / q2), static_cast<T>(-std::sin(t) / q2));
          }
      }
    spec_ = AlignedBuffer<Complex>(nn);
    work_ = AlignedBuffer<Complex>(nn);
    acc_ = AlignedBuffer<Complex>(nn);
    u_ = AlignedBuffer<Complex>(pix.size());
    dphi_ = AlignedBuffer<T>(pix.size());
    support_.resize(na_);
    std::iota(support_.begin(), support_.end(), Eigen::Index(0));
    setup_separable(pix, fft);
  }

  int n() const noexcept { return n_; }
  /// True when the model runs the separable 1-D passes (one channel, a separable mask).
  bool separable() const noexcept { return sep_ != nullptr; }
  int bin() const noexcept { return m_; }
  double prior_weight() const noexcept { return prior_.weight(); }
  void set_prior_centre(const T* c0) noexcept { prior_.set_centre(c0); }
  /// True when a plan the model executes may allocate (Fft2::may_allocate).
  bool fft_may_allocate() const {
    if (sep_) return detail::may_allocate(sep_->description(), sizeof(T));
    return fft_.may_allocate() || pruned_->may_allocate();
  }

  // ---- NOPE's model interface (nope.hpp) ----
  std::size_t unknowns() const noexcept { return na_; }
  std::size_t data_size() const noexcept { return static_cast<std::size_t>(n_) * n_; }
  const std::vector<Eigen::Index>& support() const noexcept { return support_; }

  /// Evaluate at commands c (actuators), keeping the fine field and the channels' fields.
  void set_point(const T* c) noexcept {
    if (sep_) {
      sep_set_point(c);
      prior_.set_point(c);
      return;
    }
    const std::size_t np = chi_.size();
    for (std::size_t j = 0; j < np; ++j) {
      T phi = 0;
      for (int k = inf_.row_start[j]; k < inf_.row_start[j + 1]; ++k) phi += inf_.row_val[k] * c[inf_.row_act[k]];
      u_[j] = Complex(chi_[j] * std::cos(phi), -chi_[j] * std::sin(phi));
    }
    spectrum(u_.data());
    const std::size_t nn = data_size();
    for (int ch = 0; ch < nc_; ++ch) {
      Complex* a = A_[static_cast<std::size_t>(ch)].data();
      const Complex* mk = sensor_.mask(ch);
      for (std::size_t i = 0; i < nn; ++i) a[i] = mk[i] * acc_[i];
      fft_.backward(a);
    }
    prior_.set_point(c);
  }

  /// The noise-free detector frame F(c) (n*n) at the current point.
  void frame(T* out) const noexcept {
    const std::size_t nn = data_size();
    if (sep_) {
      const T* a = reinterpret_cast<const T*>(A_[0].data());
      const T w = weight_;
      for (std::size_t i = 0; i < nn; ++i) out[i] = w * (a[2 * i] * a[2 * i] + a[2 * i + 1] * a[2 * i + 1]);
      return;
    }
    for (std::size_t i = 0; i < nn; ++i) out[i] = T(0);
    for (int ch = 0; ch < nc_; ++ch) {
      const Complex* a = A_[static_cast<std::size_t>(ch)].data();
      const T w = sensor_.channel_weight(ch);
      for (std::size_t i = 0; i < nn; ++i) out[i] += w * std::norm(a[i]);
    }
  }

  double residual(const T* s, T* r) noexcept {
    if (sep_) {  // r = s - w |A|^2 in one pass, then its norm over independent lanes (reduce.hpp)
      const std::size_t nn = data_size();
      const T* a = reinterpret_cast<const T*>(A_[0].data());
      const T w = weight_;
      for (std::size_t i = 0; i < nn; ++i) r[i] = s[i] - w * (a[2 * i] * a[2 * i] + a[2 * i + 1] * a[2 * i + 1]);
      return detail::lane_sum(0, nn, [&](std::size_t i) { return double(r[i]) * r[i]; }) + prior_.residual();
    }
    frame(r);
    return detail::subtract_from_data(s, r, data_size()) + prior_.residual();
  }

  /// g = F'(c)^* r (actuators), minus the prior's gradient.
  void adjoint_on_support(const T* r, T* g) noexcept {
    if (sep_) {
      sep_adjoint(r, g);
      prior_.subtract_gradient(g);
      return;
    }
    const std::size_t nn = data_size();
    for (std::size_t i = 0; i < nn; ++i) acc_[i] = Complex(0);
    for (int ch = 0; ch < nc_; ++ch) {
      const Complex* a = A_[static_cast<std::size_t>(ch)].data();
      const T w = sensor_.channel_weight(ch);
      for (std::size_t i = 0; i < nn; ++i) work_[i] = (w * r[i]) * a[i];
      fft_.forward(work_.data());
      // the stored mask carries the n^-2 of F^-1, so that with the unnormalised backward
      // transform below E_q = m^-2 F^-1(conj(ramp_q) sum_c conj(M_c) F(w_c r A_c)) exactly
      const Complex* mk = sensor_.mask(ch);
      for (std::size_t i = 0; i < nn; ++i) acc_[i] += std::conj(mk[i]) * work_[i];
    }
    const int q2 = m_ * m_;
    for (int q = 0; q < q2; ++q) {
      const Complex* ar = aramp_[static_cast<std::size_t>(q)].data();
      for (std::size_t i = 0; i < nn; ++i) work_[i] = ar[i] * acc_[i];
      pruned_->backward_rows(work_.data());  // right on the pupil box's rows
      for (int k = q_start_[static_cast<std::size_t>(q)]; k < q_start_[static_cast<std::size_t>(q) + 1]; ++k) {
        const auto j = static_cast<std::size_t>(q_pix_[static_cast<std::size_t>(k)]);
        dphi_[j] = T(2) * std::imag(u_[j] * std::conj(work_[pix_d_[j]]));
      }
    }
    for (std::size_t a = 0; a < na_; ++a) {
      T s = 0;
      for (int k = inf_.col_start[a]; k < inf_.col_start[a + 1]; ++k) s += inf_.col_val[k] * dphi_[inf_.col_pix[k]];
      g[a] = s;
    }
    prior_.subtract_gradient(g);
  }

  /// out = F'(c) h (n*n); returns ||out||^2 plus the prior's mu ||L h||^2.
  double derivative(const T* h, T* out) noexcept {
    if (sep_) return sep_derivative(h, out) + prior_.direction_norm2(h);
    const std::size_t np = chi_.size();
    for (std::size_t j = 0; j < np; ++j) {
      T d = 0;
      for (int k = inf_.row_start[j]; k < inf_.row_start[j + 1]; ++k) d += inf_.row_val[k] * h[inf_.row_act[k]];
      dphi_[j] = d;
    }
    spectrum(u_.data(), true);
    const std::size_t nn = data_size();
    for (std::size_t i = 0; i < nn; ++i) out[i] = T(0);
    for (int ch = 0; ch < nc_; ++ch) {
      const Complex* a = A_[static_cast<std::size_t>(ch)].data();
      const Complex* mk = sensor_.mask(ch);
      for (std::size_t i = 0; i < nn; ++i) work_[i] = mk[i] * acc_[i];
      fft_.backward(work_.data());
      const T w2 = T(2) * sensor_.channel_weight(ch);
      for (std::size_t i = 0; i < nn; ++i)
        out[i] += w2 * (a[i].real() * work_[i].real() + a[i].imag() * work_[i].imag());
    }
    return detail::data_norm2(out, nn) + prior_.direction_norm2(h);
  }

 private:
  static FftOptions estimate_options() {
    FftOptions o;
    o.planner = Planner::Estimate;
    return o;
  }
  static int check_m(int m) {
    if (m < 1) throw std::invalid_argument("m: fine points per pixel side must be >= 1, got " + std::to_string(m));
    return m;
  }
  static void check(const FriedDM<T>& mirror, const Sensor<T>& sensor, int m, const T* fine_pupil, double prior) {
    if (mirror.grid() != m * sensor.n())
      throw std::invalid_argument("mirror: its grid (" + std::to_string(mirror.grid()) + ") must be m times the sensor's (" +
                                  std::to_string(m * sensor.n()) + ")");
    if (!fine_pupil) throw std::invalid_argument("fine_pupil: needed");
    if (!(std::isfinite(prior) && prior >= 0)) throw std::invalid_argument("prior: must be finite and >= 0");
  }

  // ---- the separable path ----

  // the 1-D passes, on f = m n point lines (the fine grid's) and n point lines:
  //   XF: f-point forward along the box's R rows, bx_ -> sx_ (bx_'s zeros kept)
  //   XB: n-point inverse along the box's rows of gy_, in place
  //   YF: f-point forward down gy_'s n columns, gy_ -> sy_ (gy_'s zero rows kept)
  //   YB: n-point inverse down the columns of an n x n array, in place
  // and the adjoint's
  //   YA: n-point forward down the columns of an n x n array, in place
  //   YI: f-point inverse down ty_'s n columns, ty_ -> sy_ (ty_'s zero rows kept)
  //   XA: n-point forward along the box's rows of sy_, in place
  //   XI: f-point inverse along tx_'s R rows, tx_ -> sx_ (tx_'s zeros kept)
  enum : std::size_t { XF, XB, YF, YB, YA, YI, XA, XI, kPasses };

  void setup_separable(const std::vector<Eigen::Index>& pix, const FftOptions& fft) {
    if (nc_ != 1) return;
    std::vector<std::complex<double>> a, b;
    if (!detail::separable_factors(sensor_.mask(0), n_, a, b)) return;
    const int n = n_, f = m_ * n_;
    int r0 = f, r1 = 0;
    for (auto p : pix) {
      const int y = static_cast<int>(p / f);
      r0 = std::min(r0, y), r1 = std::max(r1, y + 1);
    }
    fr0_ = r0, rows_ = r1 - r0, f_ = f, h_ = (n + 1) / 2;
    const auto R = static_cast<std::size_t>(rows_), fn = static_cast<std::size_t>(f) * n;
    box_.resize(pix.size());
    for (std::size_t j = 0; j < pix.size(); ++j)
      box_[j] = static_cast<std::size_t>(pix[j]) - static_cast<std::size_t>(r0) * f;
    bx_ = AlignedBuffer<Complex>(R * f);
    sx_ = AlignedBuffer<Complex>(R * f);
    tx_ = AlignedBuffer<Complex>(R * f);
    gy_ = AlignedBuffer<Complex>(fn);
    sy_ = AlignedBuffer<Complex>(fn);
    ty_ = AlignedBuffer<Complex>(fn);
    // c_x = t b as (Re, Re) and (-Im, Im) per frequency (and (Im, -Im) for its
    // conjugate); c_y = t a / m^2 as (Re, Im) per frequency
    const double pi = 3.14159265358979323846, cc = (1.0 - m_) / (2.0 * m_);
    const auto n2 = 2 * static_cast<std::size_t>(n);
    cx_re_ = AlignedBuffer<T>(n2), cx_im_ = AlignedBuffer<T>(n2), cxc_im_ = AlignedBuffer<T>(n2);
    cy_ = AlignedBuffer<T>(n2);
    for (int k = 0; k < n; ++k) {
      const double fk = k < h_ ? k : k - n;
      const std::complex<double> t = std::polar(1.0, -2 * pi * fk * cc / n);
      const std::complex<double> x = t * b[static_cast<std::size_t>(k)];
      const std::complex<double> y = t * a[static_cast<std::size_t>(k)] / double(m_ * m_);
      const auto i = 2 * static_cast<std::size_t>(k);
      cx_re_[i] = cx_re_[i + 1] = static_cast<T>(x.real());
      cx_im_[i] = static_cast<T>(-x.imag()), cx_im_[i + 1] = static_cast<T>(x.imag());
      cxc_im_[i] = -cx_im_[i], cxc_im_[i + 1] = -cx_im_[i + 1];
      cy_[i] = static_cast<T>(y.real()), cy_[i + 1] = static_cast<T>(y.imag());
    }
    weight_ = sensor_.channel_weight(0);
    const std::size_t np = pix.size();
    phase_ = AlignedBuffer<T>(np), cos_ = AlignedBuffer<T>(np), sin_ = AlignedBuffer<T>(np);
    // H_P's rows with kRow entries each (the bilinear Fried mirror's: every fine pixel in one
    // actuator cell): the phase's sums unrolled, in the same order (the same bits)
    rows4_ = true;
    for (std::size_t j = 0; j < np; ++j) rows4_ = rows4_ && inf_.row_start[j + 1] - inf_.row_start[j] == kRow;
    // H_P's columns padded to the longest with zero weights on a zero slot of dphi_ (at np):
    // each adds an exact 0, the sum is the compact one's
    col_len_ = 0;
    for (std::size_t a = 0; a < na_; ++a) col_len_ = std::max(col_len_, inf_.col_start[a + 1] - inf_.col_start[a]);
    const auto cl = static_cast<std::size_t>(col_len_);
    col_pix_.assign(na_ * cl, static_cast<int>(np));
    col_val_.assign(na_ * cl, T(0));
    for (std::size_t a = 0; a < na_; ++a)
      for (int k = inf_.col_start[a]; k < inf_.col_start[a + 1]; ++k) {
        const auto at = a * cl + static_cast<std::size_t>(k - inf_.col_start[a]);
        col_pix_[at] = inf_.col_pix[k], col_val_[at] = inf_.col_val[k];
      }
    dphi_ = AlignedBuffer<T>(np + 1);  // zero at np, always
    auto sep = std::make_unique<detail::PassSet<T, kPasses>>();
    bool ok = false;
    {
      AlignedBuffer<Complex> s1(fn), s2(fn);
      Complex* x = s1.data();
      Complex* y = s2.data();
      Complex* xb = x + static_cast<std::size_t>(r0) * n;  // the box's rows of an f x n array
      auto& P = sep->pass;
      std::lock_guard<std::mutex> lock(detail::planner_mutex());
      const unsigned flags = detail::begin_planning_locked<T>(fft);
      const bool choose = fft.planner != Planner::Estimate;
      ok = P[XF].plan(f, rows_, x, 1, f, y, 1, f, FFTW_FORWARD, flags, choose, true) &&
           P[XB].plan(n, rows_, xb, 1, n, xb, 1, n, FFTW_BACKWARD, flags, choose, false) &&
           P[YF].plan(f, n, x, n, 1, y, n, 1, FFTW_FORWARD, flags, choose, true) &&
           P[YB].plan(n, n, x, n, 1, x, n, 1, FFTW_BACKWARD, flags, choose, false) &&
           P[YA].plan(n, n, x, n, 1, x, n, 1, FFTW_FORWARD, flags, choose, false) &&
           P[YI].plan(f, n, x, n, 1, y, n, 1, FFTW_BACKWARD, flags, choose, true) &&
           P[XA].plan(n, rows_, xb, 1, n, xb, 1, n, FFTW_FORWARD, flags, choose, false) &&
           P[XI].plan(f, rows_, x, 1, f, y, 1, f, FFTW_BACKWARD, flags, choose, true);
      if (ok && !fft.wisdom_file.empty()) detail::fftw<T>::export_wisdom(fft.wisdom_file.c_str());
    }
    if (!ok) throw std::runtime_error("SubpixelModel: FFTW could not make a plan");  // sep's plans freed under the lock
    sep_ = std::move(sep);
  }

  // d[0, 2 len) = c . s elementwise for complex values as (re, im) pairs, the factor c as
  // re = (Re c, Re c), im = (-Im c, Im c) per value (no shuffles: the compiler vectorises it)
  static void mul_pairs(T* d, const T* s, const T* re, const T* im, std::size_t len) noexcept {
    for (std::size_t j = 0; j < 2 * len; j += 2) {
      const T x = s[j], y = s[j + 1];
      d[j] = re[j] * x + im[j] * y;
      d[j + 1] = re[j + 1] * y + im[j + 1] * x;
    }
  }
  // d[0, 2 len) = (cr + i ci) s for one complex factor
  static void mul_scalar(T* d, const T* s, T cr, T ci, std::size_t len) noexcept {
    for (std::size_t j = 0; j < 2 * len; j += 2) {
      const T x = s[j], y = s[j + 1];
      d[j] = cr * x - ci * y;
      d[j + 1] = cr * y + ci * x;
    }
  }

  // dst (n x n) = F_n^-1 (M . U) for the fine field held in bx_ (the box's rows, zero off
  // the pupil): the x passes, then the y passes (see the header)
  void apply(Complex* dst) noexcept {
    const auto& P = sep_->pass;
    const auto n = static_cast<std::size_t>(n_), f = static_cast<std::size_t>(f_), h = static_cast<std::size_t>(h_);
    Complex* rows = gy_.data() + static_cast<std::size_t>(fr0_) * n;
    P[XF].execute(bx_.data(), sx_.data());
    for (int r = 0; r < rows_; ++r) {  // kept at the places P(kx), times c_x
      const T* src = reinterpret_cast<const T*>(sx_.data() + static_cast<std::size_t>(r) * f);
      T* d = reinterpret_cast<T*>(rows + static_cast<std::size_t>(r) * n);
      mul_pairs(d, src, cx_re_.data(), cx_im_.data(), h);
      mul_pairs(d + 2 * h, src + 2 * (h + f - n), cx_re_.data() + 2 * h, cx_im_.data() + 2 * h, n - h);
    }
    P[XB].execute(rows, rows);
    P[YF].execute(gy_.data(), sy_.data());
    for (std::size_t k = 0; k < n; ++k) {  // kept at the rows P(ky), times c_y
      const std::size_t p = k < h ? k : k + f - n;
      mul_scalar(reinterpret_cast<T*>(dst + k * n), reinterpret_cast<const T*>(sy_.data() + p * n), cy_[2 * k],
                 cy_[2 * k + 1], n);
    }
    P[YB].execute(dst, dst);
  }

  // out[j] = (H_P v)[j] on the pupil's pixels
  void pupil_phase(const T* v, T* out) const noexcept {
    const std::size_t np = chi_.size();
    if (rows4_) {
      const int* act = inf_.row_act.data();
      const T* val = inf_.row_val.data();
      for (std::size_t j = 0; j < np; ++j) {
        T phi = 0;
        for (int k = 0; k < kRow; ++k) phi += val[kRow * j + k] * v[act[kRow * j + k]];
        out[j] = phi;
      }
      return;
    }
    for (std::size_t j = 0; j < np; ++j) {
      T phi = 0;
      for (int k = inf_.row_start[j]; k < inf_.row_start[j + 1]; ++k) phi += inf_.row_val[k] * v[inf_.row_act[k]];
      out[j] = phi;
    }
  }

  void sep_set_point(const T* c) noexcept {
    const std::size_t np = chi_.size();
    pupil_phase(c, phase_.data());
    detail::sincos(phase_.data(), cos_.data(), sin_.data(), np);  // one vectorised pass (sensor.hpp)
    Complex* bx = bx_.data();
    for (std::size_t j = 0; j < np; ++j) {
      const Complex u(chi_[j] * cos_[j], -chi_[j] * sin_[j]);
      u_[j] = u;
      bx[box_[j]] = u;
    }
    apply(A_[0].data());
  }

  double sep_derivative(const T* h, T* out) noexcept {
    const std::size_t np = chi_.size();
    Complex* bx = bx_.data();
    T* d = phase_.data();  // the set point's phase is not needed again
    pupil_phase(h, d);
    for (std::size_t j = 0; j < np; ++j) bx[box_[j]] = Complex(d[j] * u_[j].imag(), -d[j] * u_[j].real());  // du = -i u (H h)
    apply(work_.data());
    const std::size_t nn = data_size();
    const T* a = reinterpret_cast<const T*>(A_[0].data());
    const T* w = reinterpret_cast<const T*>(work_.data());
    const T w2 = T(2) * weight_;
    for (std::size_t i = 0; i < nn; ++i) out[i] = w2 * (a[2 * i] * w[2 * i] + a[2 * i + 1] * w[2 * i + 1]);
    return detail::lane_sum(0, nn, [&](std::size_t i) { return double(out[i]) * out[i]; });
  }

  void sep_adjoint(const T* r, T* g) noexcept {
    const auto& P = sep_->pass;
    const auto n = static_cast<std::size_t>(n_), f = static_cast<std::size_t>(f_), h = static_cast<std::size_t>(h_);
    const std::size_t nn = n * n;
    {  // z = w r A
      const T* a = reinterpret_cast<const T*>(A_[0].data());
      T* z = reinterpret_cast<T*>(work_.data());
      const T w = weight_;
      for (std::size_t i = 0; i < nn; ++i) {
        const T v = w * r[i];
        z[2 * i] = v * a[2 * i], z[2 * i + 1] = v * a[2 * i + 1];
      }
    }
    P[YA].execute(work_.data(), work_.data());
    for (std::size_t k = 0; k < n; ++k) {  // times conj(c_y), into the rows P(ky) of ty_ (the others stay 0)
      const std::size_t p = k < h ? k : k + f - n;
      mul_scalar(reinterpret_cast<T*>(ty_.data() + p * n), reinterpret_cast<const T*>(work_.data() + k * n), cy_[2 * k],
                 -cy_[2 * k + 1], n);
    }
    P[YI].execute(ty_.data(), sy_.data());
    Complex* rows = sy_.data() + static_cast<std::size_t>(fr0_) * n;  // only the box's rows are read on
    P[XA].execute(rows, rows);
    for (int q = 0; q < rows_; ++q) {  // times conj(c_x), into the places P(kx) of tx_'s rows (the others stay 0)
      T* d = reinterpret_cast<T*>(tx_.data() + static_cast<std::size_t>(q) * f);
      const T* src = reinterpret_cast<const T*>(rows + static_cast<std::size_t>(q) * n);
      mul_pairs(d, src, cx_re_.data(), cxc_im_.data(), h);
      mul_pairs(d + 2 * (h + f - n), src + 2 * h, cx_re_.data() + 2 * h, cxc_im_.data() + 2 * h, n - h);
    }
    P[XI].execute(tx_.data(), sx_.data());
    // 2 Im(u conj(E)) on the pupil, then H_P^T
    const std::size_t np = chi_.size();
    const Complex* E = sx_.data();
    for (std::size_t j = 0; j < np; ++j) {
      const Complex e = E[box_[j]], u = u_[j];
      dphi_[j] = T(2) * (u.imag() * e.real() - u.real() * e.imag());
    }
    const auto cl = static_cast<std::size_t>(col_len_);
    const int* cp = col_pix_.data();
    const T* cv = col_val_.data();
    const T* v = dphi_.data();
    for (std::size_t a = 0; a < na_; ++a) {
      T s = 0;
      for (std::size_t k = 0; k < cl; ++k) s += cv[a * cl + k] * v[cp[a * cl + k]];
      g[a] = s;
    }
  }

  // ---- the 2-D path ----

  // acc_ = sum_q ramp_q . F(v_q) for the fine-point values v (compact on the pupil),
  // written into the polyphase parts (zero off the pupil); v = u, or with derivative
  // set, v = -i u dphi (the derivative's du)
  void spectrum(const Complex* v, bool derivative = false) noexcept {
    const std::size_t np = chi_.size();
    for (std::size_t j = 0; j < np; ++j) {
      Complex z = v[j];
      if (derivative) {
        z *= dphi_[j];
        z = Complex(z.imag(), -z.real());
      }
      fields_[static_cast<std::size_t>(pix_q_[j])][pix_d_[j]] = z;
    }
    const std::size_t nn = data_size();
    const int q2 = m_ * m_;
    for (int q = 0; q < q2; ++q) {
      const auto k = static_cast<std::size_t>(q);
      if (q == 0) {
        pruned_->forward(fields_[k].data(), acc_.data(), ramp_[k].data());
      } else {
        pruned_->forward(fields_[k].data(), spec_.data(), ramp_[k].data());
        for (std::size_t i = 0; i < nn; ++i) acc_[i] += spec_[i];
      }
    }
  }

  int n_, m_;
  std::size_t na_;
  int nc_;
  const Sensor<T>& sensor_;
  CommandPrior<T> prior_;
  Fft2<T> fft_;
  std::unique_ptr<PrunedFft2<T>> pruned_;
  std::vector<int> pix_q_, q_start_, q_pix_;
  std::vector<std::size_t> pix_d_;
  std::vector<T> chi_;
  detail::CompactInfluence<T> inf_;  // H_P's compact rows and columns
  std::vector<AlignedBuffer<Complex>> ramp_, aramp_, fields_, A_;  // per fine point q / per channel
  AlignedBuffer<Complex> spec_, work_, acc_, u_;
  AlignedBuffer<T> dphi_;
  std::vector<Eigen::Index> support_;
  // the separable path (null: the 2-D path)
  std::unique_ptr<detail::PassSet<T, kPasses>> sep_;
  int fr0_ = 0, rows_ = 0, f_ = 0, h_ = 0;  // the fine box's first row and rows; f = m n; (n + 1) / 2
  T weight_ = T(1);
  std::vector<std::size_t> box_;  // each pupil pixel's place in bx_ / sx_ (R x f)
  static constexpr int kRow = 4;
  bool rows4_ = false;  // every pixel's row of H_P has kRow entries
  int col_len_ = 0;     // the longest column of H_P; col_pix_, col_val_: the columns padded to it
  std::vector<int> col_pix_;
  std::vector<T> col_val_;
  AlignedBuffer<T> phase_, cos_, sin_;
  AlignedBuffer<Complex> bx_, sx_, tx_, gy_, sy_, ty_;
  AlignedBuffer<T> cx_re_, cx_im_, cxc_im_, cy_;
};

}  // namespace fwfs
