// fwfs/mvm.hpp -- linear reconstruction by a matrix-vector product (docs/spec.md section 5):
// commands = R (signal(frame) - reference).
//
// Signals: full frame, s = frame / sum(frame) over all N x N pixels; or the pupils-only
// slope maps of a separated-image sensor (ImageGeometry), [sx; sy] on the pupil's
// pixels. The same signal() serves calibration (push-pull interaction matrices, built
// in Python) and real time. R is float (rows: actuators), applied as one Eigen gemv
// into preallocated buffers; reconstruct() never allocates and leaves the commands
// untouched when the frame is not finite or has no flux.
#pragma once

#include <Eigen/Core>

#include <cmath>
#include <cstddef>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "geometry.hpp"

namespace fwfs {

enum class SignalKind { FullFrame, Slopes };

template <class T>
class MVM {
 public:
  using Matrix = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  using Vector = Eigen::Matrix<T, Eigen::Dynamic, 1>;

  /// n: grid; kind: the signal; geometry: needed (and copied) for slopes.
  MVM(int n, SignalKind kind, const ImageGeometry<T>* geometry = nullptr) : n_(n), kind_(kind) {
    if (n < 2) throw std::invalid_argument("N: must be >= 2");
    if (kind == SignalKind::Slopes) {
      if (!geometry || !geometry->has_slopes())
        throw std::invalid_argument("signal: slopes need a sensor with separated images and slope coefficients");
      geometry_ = std::make_unique<ImageGeometry<T>>(*geometry);
      const std::size_t box = static_cast<std::size_t>(geometry_->rows()) * geometry_->cols();
      sx_.resize(static_cast<Eigen::Index>(box));
      sy_.resize(static_cast<Eigen::Index>(box));
      for (int p : geometry_->box_pupil_pixels()) inside_.push_back(static_cast<std::size_t>(p));
      length_ = static_cast<Eigen::Index>(2 * inside_.size());
    } else {
      length_ = static_cast<Eigen::Index>(n) * n;
    }
    signal_.resize(length_);
  }

  SignalKind kind() const noexcept { return kind_; }
  Eigen::Index signal_length() const noexcept { return length_; }
  Eigen::Index actuators() const noexcept { return R_.rows(); }

  /// The signal of a frame into out (signal_length()); false (out untouched) when the
  /// frame is not finite or has no positive flux.
  bool signal(const T* frame, T* out) noexcept {
    const std::size_t nn = static_cast<std::size_t>(n_) * n_;
    double total = 0;
    for (std::size_t i = 0; i < nn; ++i) total += frame[i];
    if (!std::isfinite(total) || !(total > 0)) return false;
    if (kind_ == SignalKind::FullFrame) {
      const T inv = static_cast<T>(1.0 / total);
      for (std::size_t i = 0; i < nn; ++i) out[i] = frame[i] * inv;
      return true;
    }
    if (!geometry_->slopes(frame, sx_.data(), sy_.data())) return false;
    const std::size_t m = inside_.size();
    for (std::size_t k = 0; k < m; ++k) out[k] = sx_[inside_[k]], out[m + k] = sy_[inside_[k]];
    return true;
  }

  /// Sets R (actuators x signal_length(), row-major) and the reference signal.
  void set_reconstructor(const T* R, Eigen::Index actuators, const T* reference) {
    if (actuators < 1) throw std::invalid_argument("R: needs at least one actuator row");
    R_ = Eigen::Map<const Matrix>(R, actuators, length_);
    reference_ = Eigen::Map<const Vector>(reference, length_);
  }

  /// commands = R (signal(frame) - reference); false (commands untouched) for a bad frame.
  bool reconstruct(const T* frame, T* commands) noexcept {
    if (R_.size() == 0 || !signal(frame, signal_.data())) return false;
    signal_ -= reference_;
    Eigen::Map<Vector>(commands, R_.rows()).noalias() = R_ * signal_;
    return true;
  }

 private:
  int n_;
  SignalKind kind_;
  std::unique_ptr<ImageGeometry<T>> geometry_;
  std::vector<std::size_t> inside_;
  Eigen::Index length_ = 0;
  Vector sx_, sy_, signal_, reference_;
  Matrix R_;
};

/// Former name, kept for source compatibility.
template <class T>
using Mvm [[deprecated("renamed fwfs::MVM")]] = MVM<T>;

}  // namespace fwfs
