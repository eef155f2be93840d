// fwfs/command_model.hpp -- the command-space oversampled model: NOPE's forward model
// with the mirror commands as its unknowns (docs/spec.md section 4, "NOPE over any forward
// model").
//
// The optics are evaluated on an m-times finer pupil grid with the same focal sampling
// (a Sensor<T> on the (m N)^2 grid) and binned to the N x N detector:
//     F(c)       = B I_m(H_m c) / m^2                 B: sum over m x m blocks
//     F'(c) h    = B I_m'(H_m c) H_m h / m^2
//     F'(c)^* r  = H_m^T I_m'(H_m c)^* B^T r / m^2    B^T: copy each pixel to its block
// H_m the mirror's influence on the fine grid (a FriedDM<T> on that grid), with the
// optional Laplacian prior of command_prior.hpp (set_prior_centre) folded into the three
// terms. Data are unweighted (W = 1).
// Every buffer is made at construction; no call below allocates.
#pragma once

#include <Eigen/Core>
#include <Eigen/Sparse>

#include <cmath>
#include <cstddef>
#include <numeric>
#include <stdexcept>
#include <string>
#include <vector>

#include "command_prior.hpp"
#include "fft.hpp"
#include "mirror.hpp"
#include "sensor.hpp"

namespace fwfs {

template <class T>
class CommandModel : public CommandModelBase<CommandModel<T>, T> {
  using Base = CommandModelBase<CommandModel<T>, T>;

 public:
  /// mirror: the Fried mirror on the fine grid; sensor: the optics on the same fine
  /// grid; bin: the oversampling m (the fine grid is m N); prior: relative weight of the
  /// Laplacian prior (0: none). Both objects are used, not copied, and must outlive
  /// the model (whose set_point changes the sensor's phase).
  CommandModel(const FriedDM<T>& mirror, Sensor<T>& sensor, int bin, double prior = 0.0)
      : Base(mirror, sensor, bin, prior), dm_(mirror), sensor_(sensor) {
    const std::size_t fine = static_cast<std::size_t>(sensor.n()) * sensor.n();
    fine_phase_ = AlignedBuffer<T>(fine);
    fine_frame_ = AlignedBuffer<T>(fine);
    fine_grad_ = AlignedBuffer<T>(fine);
  }

  /// The noise-free detector frame F(c) (N*N) at the current point.
  void frame(T* out) noexcept {
    sensor_.intensity(fine_frame_.data());
    bin_down(fine_frame_.data(), out);
  }

  // ---- NOPE's model interface (nope.hpp; unknowns, data_size, support, residual: Base) ----
  void set_point(const T* c) noexcept {
    dm_.phase(c, fine_phase_.data());
    sensor_.set_phase(fine_phase_.data());
    prior_.set_point(c);
  }

  void adjoint_on_support(const T* r, T* g) noexcept {
    // B^T r / m^2 on the fine grid, then the fine sensor's adjoint (on its pupil only:
    // fine_grad_ stays 0 elsewhere), then H^T
    const int fine = sensor_.n();
    const T inv = T(1) / static_cast<T>(m_ * m_);
    for (int y = 0; y < fine; ++y)
      for (int x = 0; x < fine; ++x)
        fine_frame_[static_cast<std::size_t>(y) * fine + x] =
            r[static_cast<std::size_t>(y / m_) * n_ + x / m_] * inv;
    sensor_.adjoint_on_support(fine_frame_.data(), fine_grad_.data());
    dm_.phase_adjoint(fine_grad_.data(), g);
    prior_.subtract_gradient(g);
  }

  double derivative(const T* h, T* out) noexcept {
    dm_.phase(h, fine_phase_.data());
    sensor_.derivative(fine_phase_.data(), fine_frame_.data());
    bin_down(fine_frame_.data(), out);
    return this->direction_norm2(out, h);
  }

 private:
  // out (n x n) = sum over m x m blocks of fine / m^2
  void bin_down(const T* fine, T* out) const noexcept {
    const int f = sensor_.n();
    const T inv = T(1) / static_cast<T>(m_ * m_);
    for (int y = 0; y < n_; ++y)
      for (int x = 0; x < n_; ++x) {
        T acc = 0;
        for (int a = 0; a < m_; ++a) {
          const T* row = fine + static_cast<std::size_t>(y * m_ + a) * f + x * m_;
          for (int b = 0; b < m_; ++b) acc += row[b];
        }
        out[static_cast<std::size_t>(y) * n_ + x] = acc * inv;
      }
  }

  using Base::m_;
  using Base::n_;
  using Base::prior_;
  const FriedDM<T>& dm_;
  Sensor<T>& sensor_;
  AlignedBuffer<T> fine_phase_, fine_frame_, fine_grad_;
};

}  // namespace fwfs
