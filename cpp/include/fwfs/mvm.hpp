// fwfs/mvm.hpp -- linear reconstruction by a matrix-vector product (docs/spec.md section 5):
// commands = R (signal(frame) - reference).
//
// Signals: full frame, s = frame / sum(frame) over all N x N pixels; or the pupils-only
// slope maps of a separated-image sensor (ImageGeometry), [sx; sy] on the pupil's
// pixels. The same signal() serves calibration (push-pull interaction matrices, built
// in Python) and real time. R is float (rows: actuators), applied as one Eigen gemv
// into preallocated buffers; reconstruct() never allocates, never throws and returns an
// MvmStatus: a refused frame (not finite, no flux) or a non-finite result leaves the
// commands untouched.
#pragma once

#include <Eigen/Core>

#include <cmath>
#include <cstddef>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "geometry.hpp"
#include "pool.hpp"

namespace fwfs {

enum class SignalKind { FullFrame, Slopes };

/// How an MVM::reconstruct() call ended (the style of NopeStatus and PipelineStatus).
enum class MvmStatus : int {
  Ok = 0,               ///< commands written
  NonFiniteFrame = 1,   ///< the frame (or its sum) had NaN/inf: commands untouched
  NoFlux = 2,           ///< the frame's sum was not > 0, or no slopes (no flux in an image): untouched
  NonFiniteResult = 3,  ///< R (signal - reference) was not finite: commands untouched
  NotCalibrated = 4,    ///< set_reconstructor() was never called: commands untouched
};

inline const char* to_string(MvmStatus s) noexcept {
  switch (s) {
    case MvmStatus::Ok: return "ok";
    case MvmStatus::NonFiniteFrame: return "non_finite_frame";
    case MvmStatus::NoFlux: return "no_flux";
    case MvmStatus::NonFiniteResult: return "non_finite_result";
    case MvmStatus::NotCalibrated: return "not_calibrated";
  }
  return "unknown";
}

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

  int n() const noexcept { return n_; }  ///< the frame's grid [pixels]
  SignalKind kind() const noexcept { return kind_; }
  Eigen::Index signal_length() const noexcept { return length_; }
  Eigen::Index actuators() const noexcept { return R_.rows(); }

  /// The signal of a frame into out (signal_length()); false (out untouched) when the
  /// frame is not finite or has no positive flux.
  bool signal(const T* frame, T* out) noexcept { return signal_status(frame, out) == MvmStatus::Ok; }

  /// signal() with the reason of a refusal (NonFiniteFrame or NoFlux; out untouched).
  /// A frame whose sum overflows counts as non-finite.
  MvmStatus signal_status(const T* frame, T* out) noexcept {
    const std::size_t nn = static_cast<std::size_t>(n_) * n_;
    double total = 0;
    for (std::size_t i = 0; i < nn; ++i) total += frame[i];
    if (!std::isfinite(total)) return MvmStatus::NonFiniteFrame;
    if (!(total > 0)) return MvmStatus::NoFlux;
    if (kind_ == SignalKind::FullFrame) {
      const T inv = static_cast<T>(1.0 / total);
      for (std::size_t i = 0; i < nn; ++i) out[i] = frame[i] * inv;
      return MvmStatus::Ok;
    }
    if (!geometry_->slopes(frame, sx_.data(), sy_.data())) return MvmStatus::NoFlux;
    const std::size_t m = inside_.size();
    for (std::size_t k = 0; k < m; ++k) out[k] = sx_[inside_[k]], out[m + k] = sy_[inside_[k]];
    return MvmStatus::Ok;
  }

  /// Sets R (actuators x signal_length(), row-major) and the reference signal.
  void set_reconstructor(const T* R, Eigen::Index actuators, const T* reference) {
    if (actuators < 1) throw std::invalid_argument("R: needs at least one actuator row");
    R_ = Eigen::Map<const Matrix>(R, actuators, length_);
    reference_ = Eigen::Map<const Vector>(reference, length_);
    result_.resize(actuators);
  }

  /// commands = R (signal(frame) - reference); any status but Ok leaves the commands
  /// untouched (the product goes to an owned buffer, copied out once it is finite).
  /// pool (optional): the product split over it by blocks of kRowGrain rows of R, each
  /// block one gemv of its rows (a row's dot product does not depend on the others), so
  /// the commands are the same bits with any number of shares for one pool size; with
  /// no pool (or one share) R is applied as one gemv, equal to the split one to rounding.
  MvmStatus reconstruct(const T* frame, T* commands, const Pool* pool = nullptr) noexcept {
    if (R_.size() == 0) return MvmStatus::NotCalibrated;
    const MvmStatus s = signal_status(frame, signal_.data());
    if (s != MvmStatus::Ok) return s;
    signal_ -= reference_;
    if (pool && pool->shares() > 1) {
      const auto rows = static_cast<std::size_t>(R_.rows());
      detail::parallel_for(pool, rows, kRowGrain, [&](std::size_t b, std::size_t e, int) {
        const auto b0 = static_cast<Eigen::Index>(b), m = static_cast<Eigen::Index>(e - b);
        result_.segment(b0, m).noalias() = R_.middleRows(b0, m) * signal_;
      });
    } else {
      result_.noalias() = R_ * signal_;
    }
    if (!result_.allFinite()) return MvmStatus::NonFiniteResult;
    Eigen::Map<Vector>(commands, R_.rows()) = result_;
    return MvmStatus::Ok;
  }

 private:
  static constexpr std::size_t kRowGrain = 64;  // rows of R per block of the split product
  int n_;
  SignalKind kind_;
  std::unique_ptr<ImageGeometry<T>> geometry_;
  std::vector<std::size_t> inside_;
  Eigen::Index length_ = 0;
  Vector sx_, sy_, signal_, reference_, result_;
  Matrix R_;
};

/// Former name, kept for source compatibility.
template <class T>
using Mvm [[deprecated("renamed fwfs::MVM")]] = MVM<T>;

}  // namespace fwfs
