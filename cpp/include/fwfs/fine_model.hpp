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
//     derivative's norm taken on the binned frame (the fine one is not formed twice).
// Equal to CommandModel<T> to rounding (tests/test_fine_model.py). Every buffer is made
// at construction; no call below allocates.
#pragma once

#include <Eigen/Core>
#include <Eigen/Sparse>

#include <algorithm>
#include <cmath>
#include <cstddef>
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
class FineModel {
 public:
  using Real = T;
  using Vector = Eigen::Matrix<T, Eigen::Dynamic, 1>;

  /// mirror: the Fried mirror on the fine grid; sensor: the optics on the same fine grid
  /// (the mirror's phase is taken on the sensor's pupil pixels); bin: the oversampling m (the fine grid
  /// is m N); prior: relative weight of the Laplacian prior (0: none). Both are used,
  /// not copied, and must outlive the model (set_point changes the sensor's phase).
  FineModel(const FriedDM<T>& mirror, Sensor<T>& sensor, int bin, double prior = 0.0)
      : sensor_(sensor), m_(bin), na_(static_cast<std::size_t>(mirror.actuators())), prior_(mirror, prior) {
    detail::check_command_model(mirror, sensor, bin, prior);
    n_ = sensor.n() / bin;
    fine_ = sensor.n();
    const std::size_t fine = static_cast<std::size_t>(fine_) * fine_;
    fine_phase_ = AlignedBuffer<T>(fine);
    fine_frame_ = AlignedBuffer<T>(fine);
    fine_grad_ = AlignedBuffer<T>(fine);
    for (std::size_t i = 0; i < fine; ++i) fine_phase_[i] = fine_grad_[i] = T(0);
    support_.resize(na_);
    std::iota(support_.begin(), support_.end(), Eigen::Index(0));
    // compact influence on the sensor's pupil pixels: rows (pixel -> actuators) and
    // columns (actuator -> pixels) of H_P
    const auto& pix = sensor.support();
    const auto& H = mirror.influence();  // row-major, grid pixels x actuators
    row_start_.assign(1, 0);
    std::vector<std::vector<std::pair<int, T>>> cols(na_);
    for (std::size_t j = 0; j < pix.size(); ++j) {
      for (typename std::decay_t<decltype(H)>::InnerIterator it(H, pix[j]); it; ++it) {
        row_act_.push_back(static_cast<int>(it.col()));
        row_val_.push_back(it.value());
        cols[static_cast<std::size_t>(it.col())].emplace_back(static_cast<int>(j), it.value());
      }
      row_start_.push_back(static_cast<int>(row_act_.size()));
    }
    col_start_.assign(1, 0);
    for (const auto& c : cols) {
      for (const auto& e : c) col_pix_.push_back(e.first), col_val_.push_back(e.second);
      col_start_.push_back(static_cast<int>(col_pix_.size()));
    }
    pix_ = pix;
  }

  int n() const noexcept { return n_; }
  int bin() const noexcept { return m_; }
  /// The prior's absolute weight mu (0 without a prior).
  double prior_weight() const noexcept { return prior_.weight(); }

  /// Centres the prior on commands c0 (actuators()); without a prior this does nothing.
  void set_prior_centre(const T* c0) noexcept {
    prior_.set_centre(c0);
  }

  /// The noise-free detector frame F(c) (N*N) at the current point.
  void frame(T* out) noexcept {
    sensor_.intensity(fine_frame_.data());
    bin_down(fine_frame_.data(), out);
  }

  // ---- NOPE's model interface (nope.hpp) ----
  std::size_t unknowns() const noexcept { return na_; }
  std::size_t data_size() const noexcept { return static_cast<std::size_t>(n_) * n_; }
  const std::vector<Eigen::Index>& support() const noexcept { return support_; }

  void set_point(const T* c) noexcept {
    pupil_phase(c, fine_phase_.data());
    sensor_.set_phase(fine_phase_.data());
    prior_.set_point(c);
  }

  double residual(const T* s, T* r) noexcept {
    frame(r);
    const std::size_t nd = data_size();
    double rr = 0;
    for (std::size_t i = 0; i < nd; ++i) {
      r[i] = s[i] - r[i];
      rr += double(r[i]) * r[i];
    }
    return rr + prior_.residual();
  }

  void adjoint_on_support(const T* r, T* g) noexcept {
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
      for (int k = col_start_[a]; k < col_start_[a + 1]; ++k) acc += col_val_[k] * v[pix_[col_pix_[k]]];
      g[a] = acc;
    }
    prior_.subtract_gradient(g);
  }

  double derivative(const T* h, T* out) noexcept {
    pupil_phase(h, fine_phase_.data());
    sensor_.derivative(fine_phase_.data(), fine_frame_.data());
    bin_down(fine_frame_.data(), out);
    const std::size_t nd = data_size();
    double norm2 = 0;
    for (std::size_t i = 0; i < nd; ++i) norm2 += double(out[i]) * out[i];
    return norm2 + prior_.direction_norm2(h);
  }

 private:
  // out = H_P c on the pupil's pixels (the others are never read by the sensor)
  void pupil_phase(const T* c, T* out) const noexcept {
    const std::size_t np = pix_.size();
    for (std::size_t j = 0; j < np; ++j) {
      T acc = 0;
      for (int k = row_start_[j]; k < row_start_[j + 1]; ++k) acc += row_val_[k] * c[row_act_[k]];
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

  Sensor<T>& sensor_;
  int m_, n_ = 0, fine_ = 0;
  std::size_t na_;
  std::vector<Eigen::Index> support_, pix_;
  std::vector<int> row_start_, row_act_, col_start_, col_pix_;
  std::vector<T> row_val_, col_val_;
  AlignedBuffer<T> fine_phase_, fine_frame_, fine_grad_;
  CommandPrior<T> prior_;
};

}  // namespace fwfs
