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
// ones to its rows), all n x n. Equal to fwfs_rt.reconstructors.subpixel (the NumPy
// reference) to rounding (tests/test_subpixel.py). Every buffer and plan is made at
// construction; no call below allocates.
#pragma once

#include <Eigen/Core>
#include <Eigen/Sparse>

#include <algorithm>
#include <cmath>
#include <complex>
#include <cstddef>
#include <memory>
#include <numeric>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include "command_prior.hpp"
#include "fft.hpp"
#include "mirror.hpp"
#include "sensor.hpp"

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
  }

  int n() const noexcept { return n_; }
  int bin() const noexcept { return m_; }
  double prior_weight() const noexcept { return prior_.weight(); }
  void set_prior_centre(const T* c0) noexcept { prior_.set_centre(c0); }
  /// True when a plan the model executes may allocate (Fft2::may_allocate).
  bool fft_may_allocate() const { return fft_.may_allocate() || pruned_->may_allocate(); }

  // ---- NOPE's model interface (nope.hpp) ----
  std::size_t unknowns() const noexcept { return na_; }
  std::size_t data_size() const noexcept { return static_cast<std::size_t>(n_) * n_; }
  const std::vector<Eigen::Index>& support() const noexcept { return support_; }

  /// Evaluate at commands c (actuators), keeping the fine field and the channels' fields.
  void set_point(const T* c) noexcept {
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
    for (std::size_t i = 0; i < nn; ++i) out[i] = T(0);
    for (int ch = 0; ch < nc_; ++ch) {
      const Complex* a = A_[static_cast<std::size_t>(ch)].data();
      const T w = sensor_.channel_weight(ch);
      for (std::size_t i = 0; i < nn; ++i) out[i] += w * std::norm(a[i]);
    }
  }

  double residual(const T* s, T* r) noexcept {
    frame(r);
    return detail::subtract_from_data(s, r, data_size()) + prior_.residual();
  }

  /// g = F'(c)^* r (actuators), minus the prior's gradient.
  void adjoint_on_support(const T* r, T* g) noexcept {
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
};

}  // namespace fwfs
