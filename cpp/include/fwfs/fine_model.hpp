// fwfs/fine_model.hpp -- the command-space model on an m-times finer phase grid in its
// real-time form (docs/spec.md section 4.11): the same operator as CommandModel<T>
// (command_model.hpp),
//     F(c)       = B I_m(H_m c) / m^2                 B: sum over m x m blocks
//     F'(c) h    = B I_m'(H_m c) H_m h / m^2
//     F'(c)^* r  = H_m^T I_m'(H_m c)^* B^T r / m^2    B^T: copy each pixel to its block
// with the optional Laplacian prior of command_prior.hpp folded in the same way, computed
// with less work per NOPE iteration:
//   - the mirror's influence only on the fine pupil's pixels, as compact rows (H_P c:
//     each pupil pixel's few actuators) and compact columns (H_P^T v: each actuator's
//     few pixels), instead of the whole grid's sparse product: the optics read the
//     phase on the pupil only (Sensor<T>), so the rest is never computed;
//   - the transforms of the fine Sensor<T> (its pruned forward transform of the
//     pupil-supported field and its row-pruned inverse for the adjoint, fft.hpp);
//   - the binning B and its transpose as row passes without divisions, and the
//     derivative's norm taken on the binned frame (the fine one is not formed twice);
//   - with one channel whose mask is separable, M(ky, kx) = a(ky) b(kx) (the pyramid's
//     exp(2 pi i o (|kx| + |ky|) / n) is; checked on the stored mask to rounding), the
//     optics' transform T w = F^-1(M . F(w)) as two 1-D passes, T = T_y T_x with
//     T_x = F_x^-1 b F_x (a forward 1-D transform, the product fused into it, the
//     inverse): for a pupil-supported field the x pass runs over the pupil box's P rows
//     only and the y pass over every column, and the adjoint T^* = T_x^* T_y^* the other
//     way round, keeping the y pass's result on the box's rows only. Per application
//     2 P + 2 n one-dimensional transforms of length n, against (P + n) + 2 n for the
//     pruned 2-D route (3 n against 3.5 n at P = n / 2). The x pass writes straight
//     into the box's rows of the y pass's input (no transposition: the y pass runs down
//     the columns), the adjoint's x pass reads its box rows in place, and the mirror's
//     phase, the pupil field and the gradient stay compact on the pupil's pixels. This
//     path does not use the sensor's state (set_point leaves its phase alone); other
//     masks take the sensor's own (2-D) transforms.
// Equal to CommandModel<T> to rounding (tests/test_fine_model.py). Every buffer and plan
// is made at construction; no call below allocates.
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
#include <limits>

#include "command_prior.hpp"
#include "fft.hpp"
#include "reduce.hpp"
#include "separable.hpp"
#include "mirror.hpp"
#include "sensor.hpp"

namespace fwfs {

template <class T>
class FineModel : public CommandModelBase<FineModel<T>, T> {
  using Base = CommandModelBase<FineModel<T>, T>;

 public:
  /// mirror: the Fried mirror on the fine grid; sensor: the optics on the same fine grid
  /// (the mirror's phase is taken on the sensor's pupil pixels); bin: the oversampling m (the fine grid
  /// is m N); prior: relative weight of the Laplacian prior (0: none). Both are used,
  /// not copied, and must outlive the model (set_point may change the sensor's phase).
  /// fft: the planning of the separable path's 1-D passes (the default Estimate plans by
  /// the sizes alone, the same in every process, as the loop's sensors).
  FineModel(const FriedDM<T>& mirror, Sensor<T>& sensor, int bin, double prior = 0.0,
            const FftOptions& fft = estimate_options())
      : Base(mirror, sensor, bin, prior), sensor_(sensor) {
    fine_ = sensor.n();
    const std::size_t fine = static_cast<std::size_t>(fine_) * fine_;
    fine_phase_ = AlignedBuffer<T>(fine);
    fine_frame_ = AlignedBuffer<T>(fine);
    fine_grad_ = AlignedBuffer<T>(fine);
    for (std::size_t i = 0; i < fine; ++i) fine_phase_[i] = fine_grad_[i] = T(0);
    // compact influence on the sensor's pupil pixels: rows (pixel -> actuators) and
    // columns (actuator -> pixels) of H_P
    const auto& pix = sensor.support();
    inf_ = detail::CompactInfluence<T>(mirror.influence(), pix, na_);
    pix_ = pix;
    setup_separable(fft);
  }

  /// True when the model evaluates the optics as separable 1-D passes (see the header).
  bool separable() const noexcept { return sep_ != nullptr; }
  /// True when one of the plans the model executes may allocate (Fft2::may_allocate).
  bool fft_may_allocate() const {
    return sep_ ? detail::may_allocate(sep_->description(), sizeof(T)) : sensor_.fft_may_allocate();
  }

  /// The noise-free detector frame F(c) (N*N) at the current point.
  void frame(T* out) noexcept {
    if (sep_) {
      bin_intensity(out);
      return;
    }
    sensor_.intensity(fine_frame_.data());
    bin_down(fine_frame_.data(), out);
  }

  // ---- NOPE's model interface (nope.hpp; unknowns, data_size, support, residual: Base) ----

  void set_point(const T* c) noexcept {
    if (sep_) {
      sep_set_point(c);
      prior_.set_point(c);
      return;
    }
    pupil_phase(c, fine_phase_.data());
    sensor_.set_phase(fine_phase_.data());
    prior_.set_point(c);
  }

  void adjoint_on_support(const T* r, T* g) noexcept {
    if (sep_) {
      sep_adjoint(r, g);
      prior_.subtract_gradient(g);
      return;
    }
    // B^T r / m^2 on the fine grid (row by row), the fine sensor's adjoint on its pupil,
    // then H_P^T from the pupil's pixels
    const T inv = T(1) / static_cast<T>(m_ * m_);
    for (int y = 0; y < n_; ++y) {
      const T* ry = r + static_cast<std::size_t>(y) * n_;
      T* f0 = fine_frame_.data() + static_cast<std::size_t>(y) * m_ * fine_;
      for (int x = 0; x < n_; ++x) {
        const T v = ry[x] * inv;
        for (int b = 0; b < m_; ++b) f0[x * m_ + b] = v;
      }
      for (int a = 1; a < m_; ++a) std::copy(f0, f0 + fine_, f0 + static_cast<std::size_t>(a) * fine_);
    }
    sensor_.adjoint_on_support(fine_frame_.data(), fine_grad_.data());
    const T* v = fine_grad_.data();
    for (std::size_t a = 0; a < na_; ++a) {
      T acc = 0;
      for (int k = inf_.col_start[a]; k < inf_.col_start[a + 1]; ++k) acc += inf_.col_val[k] * v[pix_[inf_.col_pix[k]]];
      g[a] = acc;
    }
    prior_.subtract_gradient(g);
  }

  double derivative(const T* h, T* out) noexcept {
    if (sep_) return sep_derivative(h, out) + prior_.direction_norm2(h);
    pupil_phase(h, fine_phase_.data());
    sensor_.derivative(fine_phase_.data(), fine_frame_.data());
    bin_down(fine_frame_.data(), out);
    return this->direction_norm2(out, h);
  }

 private:
  using Complex = std::complex<T>;
  using RArr = Eigen::Array<T, Eigen::Dynamic, 1>;

  static FftOptions estimate_options() {
    FftOptions o;
    o.planner = Planner::Estimate;
    return o;
  }

  // The separable path's plans: 1-D passes of length n (the fine grid) on row-major n x n
  // arrays, the x passes along P contiguous rows, the y passes down the n columns:
  //   xf: out of place (the input's zeros kept)    xa: in place    xb: inverse, in place
  //   yf: out of place (the input's zeros kept)    ya: in place    yb: inverse, in place
  // The factors' products are separate passes (scale_rows, scale_columns: written so that
  // the compiler vectorises them; the passes' own product was ~1.5x slower here).
  struct Separable {
    detail::Pass<T> xf, xa, xb, yf, ya, yb;
    std::string description() const {
      std::string d;
      for (const auto* p : {&xf, &xa, &xb, &yf, &ya, &yb}) d += p->description();
      return d;
    }
    ~Separable() {
      std::lock_guard<std::mutex> lock(detail::planner_mutex());
      for (auto* p : {&xf, &xa, &xb, &yf, &ya, &yb}) p->destroy();
    }
  };

  // One channel and M = a b^T to rounding: factor it, plan the passes, make the buffers.
  void setup_separable(const FftOptions& fft) {
    if (sensor_.channels() != 1) return;
    const int n = fine_;
    const auto nn = static_cast<std::size_t>(n) * n;
    // a(ky), b(kx) in double from the stored values, separable to rounding (separable.hpp)
    std::vector<std::complex<double>> a, b;
    if (!detail::separable_factors(sensor_.mask(0), n, a, b)) return;
    // the pupil box
    int r0 = n, r1 = 0, c0 = n, c1 = 0;
    for (auto i : pix_) {
      const int y = static_cast<int>(i / n), x = static_cast<int>(i % n);
      r0 = std::min(r0, y), r1 = std::max(r1, y + 1), c0 = std::min(c0, x), c1 = std::max(c1, x + 1);
    }
    r0_ = r0, rows_ = r1 - r0;
    const auto pn = static_cast<std::size_t>(rows_) * n;
    in_rows_ = AlignedBuffer<Complex>(pn);
    cols_in_ = AlignedBuffer<Complex>(nn);
    field_ = AlignedBuffer<Complex>(nn);
    work_ = AlignedBuffer<Complex>(nn);
    // b as (Re b, Re b) and (-Im b, Im b) per element, for b and conj(b); a and
    // w conj(a) / m^2 as (Re, Im) per row
    const auto n2 = 2 * static_cast<std::size_t>(n);
    b_re_ = AlignedBuffer<T>(n2), b_im_ = AlignedBuffer<T>(n2), bc_im_ = AlignedBuffer<T>(n2);
    a_ = AlignedBuffer<T>(n2), ac_ = AlignedBuffer<T>(n2);
    const double w = static_cast<double>(sensor_.channel_weight(0));
    const double inv = 1.0 / static_cast<double>(m_ * m_);
    for (std::size_t k = 0; k < static_cast<std::size_t>(n); ++k) {
      b_re_[2 * k] = b_re_[2 * k + 1] = static_cast<T>(b[k].real());
      b_im_[2 * k] = static_cast<T>(-b[k].imag()), b_im_[2 * k + 1] = static_cast<T>(b[k].imag());
      bc_im_[2 * k] = -b_im_[2 * k], bc_im_[2 * k + 1] = -b_im_[2 * k + 1];
      a_[2 * k] = static_cast<T>(a[k].real()), a_[2 * k + 1] = static_cast<T>(a[k].imag());
      const std::complex<double> ac = w * inv * std::conj(a[k]);
      ac_[2 * k] = static_cast<T>(ac.real()), ac_[2 * k + 1] = static_cast<T>(ac.imag());
    }
    weight_ = static_cast<T>(w);
    const auto ns = pix_.size();
    box_.resize(ns);
    for (std::size_t j = 0; j < ns; ++j) {
      const auto i = pix_[j];
      box_[j] = static_cast<std::size_t>(i) - static_cast<std::size_t>(r0) * n;  // in in_rows_
    }
    chi_ = RArr(static_cast<Eigen::Index>(ns));
    for (std::size_t j = 0; j < ns; ++j) chi_[static_cast<Eigen::Index>(j)] = sensor_.pupil()[pix_[j]];
    phase_ = RArr::Zero(static_cast<Eigen::Index>(ns));
    cos_ = RArr::Zero(static_cast<Eigen::Index>(ns));
    sin_ = RArr::Zero(static_cast<Eigen::Index>(ns));
    u_ = AlignedBuffer<Complex>(ns);
    bin_row_ = AlignedBuffer<T>(static_cast<std::size_t>(n));
    grad_ = RArr::Zero(static_cast<Eigen::Index>(ns));
    auto sep = std::make_unique<Separable>();
    bool ok = false;
    {
      AlignedBuffer<Complex> s1(nn), s2(nn);
      Complex* x = s1.data();
      Complex* y = s2.data();
      std::lock_guard<std::mutex> lock(detail::planner_mutex());
      const unsigned flags = detail::begin_planning_locked<T>(fft);
      const bool choose = fft.planner != Planner::Estimate;
      ok = sep->xf.plan(n, rows_, x, 1, n, y, 1, n, FFTW_FORWARD, flags, choose, true) &&
           sep->xa.plan(n, rows_, y, 1, n, y, 1, n, FFTW_FORWARD, flags, choose, false) &&
           sep->xb.plan(n, rows_, y, 1, n, y, 1, n, FFTW_BACKWARD, flags, choose, false) &&
           sep->yf.plan(n, n, x, n, 1, y, n, 1, FFTW_FORWARD, flags, choose, true) &&
           sep->ya.plan(n, n, y, n, 1, y, n, 1, FFTW_FORWARD, flags, choose, false) &&
           sep->yb.plan(n, n, y, n, 1, y, n, 1, FFTW_BACKWARD, flags, choose, false);
      if (ok && !fft.wisdom_file.empty()) detail::fftw<T>::export_wisdom(fft.wisdom_file.c_str());
    }
    if (!ok) throw std::runtime_error("FineModel: FFTW could not make a plan");  // sep's plans freed under the lock
    sep_ = std::move(sep);
  }

  // dst (n x n) = T w for w on the pupil box, held in in_rows_ (the box's rows, zero
  // off the pupil): the x pass into the box's rows of cols_in_ (its other rows stay 0),
  // then the y pass down every column
  void apply_T(Complex* dst) noexcept {
    Complex* box = cols_in_.data() + static_cast<std::size_t>(r0_) * fine_;
    sep_->xf.execute(in_rows_.data(), box);
    scale_rows(box, b_re_.data(), b_im_.data());
    sep_->xb.execute(box, box);
    sep_->yf.execute(cols_in_.data(), dst);
    scale_columns(dst, a_.data());
    sep_->yb.execute(dst, dst);
  }

  // each of the box's rows times b elementwise (re: (Re b, Re b), im: (-Im b, Im b))
  void scale_rows(Complex* box, const T* re, const T* im) const noexcept {
    const std::size_t n2 = 2 * static_cast<std::size_t>(fine_);
    for (int r = 0; r < rows_; ++r) {
      T* o = reinterpret_cast<T*>(box) + r * n2;
      for (std::size_t j = 0; j < n2; j += 2) {
        const T x = o[j], y = o[j + 1];
        o[j] = re[j] * x + im[j] * y;
        o[j + 1] = re[j + 1] * y + im[j + 1] * x;
      }
    }
  }

  // row k of an n x n array (the y pass's frequency k) times the factor f_k ((Re, Im) at 2 k)
  void scale_columns(Complex* data, const T* f) const noexcept {
    const auto n = static_cast<std::size_t>(fine_);
    for (std::size_t k = 0; k < n; ++k) {
      const T fr = f[2 * k], fi = f[2 * k + 1];
      T* o = reinterpret_cast<T*>(data) + 2 * k * n;
      for (std::size_t j = 0; j < 2 * n; j += 2) {
        const T x = o[j], y = o[j + 1];
        o[j] = fr * x - fi * y;
        o[j + 1] = fr * y + fi * x;
      }
    }
  }

  // the mirror's phase on the pupil's pixels, compact: out[j] = (H_P c)[j]
  void compact_phase(const T* c, T* out) const noexcept {
    const std::size_t np = pix_.size();
    for (std::size_t j = 0; j < np; ++j) {
      T acc = 0;
      for (int k = inf_.row_start[j]; k < inf_.row_start[j + 1]; ++k) acc += inf_.row_val[k] * c[inf_.row_act[k]];
      out[j] = acc;
    }
  }

  void sep_set_point(const T* c) noexcept {
    compact_phase(c, phase_.data());
    cos_ = phase_.cos();
    sin_ = phase_.sin();
    const std::size_t np = pix_.size();
    for (std::size_t j = 0; j < np; ++j) {
      const auto e = static_cast<Eigen::Index>(j);
      u_[j] = Complex(chi_[e] * cos_[e], -chi_[e] * sin_[e]);
      in_rows_[box_[j]] = u_[j];
    }
    apply_T(field_.data());
  }

  // out (N x N) = s B q(A, D) with q the pointwise product Re(conj(A) D) (|A|^2 for D = A):
  // the block's m fine rows summed into a row of n (a pass the compiler vectorises), then
  // its m adjacent entries
  void bin_product(const Complex* A, const Complex* Dp, T s, T* out) noexcept {
    const auto n = static_cast<std::size_t>(fine_);
    const T* a = reinterpret_cast<const T*>(A);
    const T* d = reinterpret_cast<const T*>(Dp);
    T* t = bin_row_.data();
    for (int Y = 0; Y < n_; ++Y) {
      for (int q = 0; q < m_; ++q) {
        const std::size_t row = 2 * (static_cast<std::size_t>(Y) * m_ + q) * n;
        const T* ar = a + row;
        const T* dr = d + row;
        if (q == 0)
          for (std::size_t x = 0; x < n; ++x) t[x] = ar[2 * x] * dr[2 * x] + ar[2 * x + 1] * dr[2 * x + 1];
        else
          for (std::size_t x = 0; x < n; ++x) t[x] += ar[2 * x] * dr[2 * x] + ar[2 * x + 1] * dr[2 * x + 1];
      }
      T* o = out + static_cast<std::size_t>(Y) * n_;
      for (int X = 0; X < n_; ++X) {
        T acc = 0;
        for (int b = 0; b < m_; ++b) acc += t[static_cast<std::size_t>(X) * m_ + b];
        o[X] = s * acc;
      }
    }
  }

  void bin_intensity(T* out) noexcept {
    bin_product(field_.data(), field_.data(), weight_ / static_cast<T>(m_ * m_), out);
  }

  double sep_derivative(const T* h, T* out) noexcept {
    compact_phase(h, grad_.data());
    const std::size_t np = pix_.size();
    for (std::size_t j = 0; j < np; ++j)  // -i h u on the box
      in_rows_[box_[j]] = Complex(grad_[j] * u_[j].imag(), -grad_[j] * u_[j].real());
    apply_T(work_.data());
    bin_product(field_.data(), work_.data(), T(2) * weight_ / static_cast<T>(m_ * m_), out);
    const std::size_t nd = this->data_size();
    return detail::lane_sum(0, nd, [&](std::size_t i) { return double(out[i]) * out[i]; });
  }

  void sep_adjoint(const T* r, T* g) noexcept {
    const int n = fine_;
    // z = A . B^T r (w / m^2 is folded into the y pass's product)
    for (int y = 0; y < n; ++y) {
      const T* a = reinterpret_cast<const T*>(field_.data() + static_cast<std::size_t>(y) * n);
      T* z = reinterpret_cast<T*>(work_.data() + static_cast<std::size_t>(y) * n);
      const T* ry = r + static_cast<std::size_t>(y / m_) * n_;
      for (int X = 0; X < n_; ++X) {
        const T v = ry[X];
        for (int b = 0; b < 2 * m_; ++b) z[2 * m_ * X + b] = a[2 * m_ * X + b] * v;
      }
    }
    sep_->ya.execute(work_.data(), work_.data());
    scale_columns(work_.data(), ac_.data());
    sep_->yb.execute(work_.data(), work_.data());
    Complex* box = work_.data() + static_cast<std::size_t>(r0_) * n;  // only the box's rows are read on
    sep_->xa.execute(box, box);
    scale_rows(box, b_re_.data(), bc_im_.data());
    sep_->xb.execute(box, box);
    // 2 Re(i conj(u) z) = -2 Im(conj(u) z) on the pupil, then H_P^T
    const std::size_t np = pix_.size();
    for (std::size_t j = 0; j < np; ++j) {
      const Complex z = box[box_[j]], u = u_[j];
      grad_[j] = T(-2) * (u.real() * z.imag() - u.imag() * z.real());
    }
    for (std::size_t a = 0; a < na_; ++a) {
      T acc = 0;
      for (int k = inf_.col_start[a]; k < inf_.col_start[a + 1]; ++k) acc += inf_.col_val[k] * grad_[inf_.col_pix[k]];
      g[a] = acc;
    }
  }

  // out = H_P c on the pupil's pixels (the others are never read by the sensor)
  void pupil_phase(const T* c, T* out) const noexcept {
    const std::size_t np = pix_.size();
    for (std::size_t j = 0; j < np; ++j) {
      T acc = 0;
      for (int k = inf_.row_start[j]; k < inf_.row_start[j + 1]; ++k) acc += inf_.row_val[k] * c[inf_.row_act[k]];
      out[pix_[j]] = acc;
    }
  }

  // out (n x n) = sum over m x m blocks of fine / m^2, row pass by row pass
  void bin_down(const T* fine, T* out) const noexcept {
    const T inv = T(1) / static_cast<T>(m_ * m_);
    for (int y = 0; y < n_; ++y) {
      T* o = out + static_cast<std::size_t>(y) * n_;
      const T* row = fine + static_cast<std::size_t>(y) * m_ * fine_;
      for (int x = 0; x < n_; ++x) {
        T acc = 0;
        for (int b = 0; b < m_; ++b) acc += row[x * m_ + b];
        o[x] = acc;
      }
      for (int a = 1; a < m_; ++a) {
        row += fine_;
        for (int x = 0; x < n_; ++x) {
          T acc = 0;
          for (int b = 0; b < m_; ++b) acc += row[x * m_ + b];
          o[x] += acc;
        }
      }
      for (int x = 0; x < n_; ++x) o[x] *= inv;
    }
  }

  using Base::m_;
  using Base::n_;
  using Base::na_;
  using Base::prior_;
  Sensor<T>& sensor_;
  int fine_ = 0;
  std::vector<Eigen::Index> pix_;
  detail::CompactInfluence<T> inf_;  // H_P's compact rows and columns
  AlignedBuffer<T> fine_phase_, fine_frame_, fine_grad_;
  // the separable path (null: the sensor's transforms)
  std::unique_ptr<Separable> sep_;
  int r0_ = 0, rows_ = 0;
  T weight_ = T(1);
  std::vector<std::size_t> box_;  // each pupil pixel's place in in_rows_ / rows_buf_
  RArr chi_, phase_, cos_, sin_, grad_;
  AlignedBuffer<Complex> u_, in_rows_, cols_in_, field_, work_;
  AlignedBuffer<T> b_re_, b_im_, bc_im_, a_, ac_;  // the factors (setup_separable)
  AlignedBuffer<T> bin_row_;                       // bin_product's row sums
};

}  // namespace fwfs
