// fwfs/pipeline.hpp -- the real-time chain from a detector frame to mirror commands
// (docs/spec.md section 8), one object that owns every stage and every buffer:
//
//   1. preprocessing: p = (frame - background) / flat on the good pixels; a bad pixel
//      takes the flat model frame's value scaled to the frame's flux (so that every
//      signal sees a neutral value there) and has weight 0 in NOPE's norms;
//   2. the seed: MVM (full frame or slopes, reference subtracted) or PCuReD (slopes,
//      reference subtracted; its taps or its row-global operators): commands c0;
//   3. k NOPE iterations on the sensor model from the seed's mirror phase phi0 = H c0,
//      on the frame scaled to the model's flux (0 iterations: the seed alone);
//   4. the regularised commands fit of NOPE's phase (commands_fit.hpp): c; the mirror's
//      registration shift (MirrorOptions) places its influence where the sensor sees it,
//      and its frozen (stuck) actuators get no increment from the seed or the fit;
//   5. the controller: integrator u_t = clip((1 - leak) u_{t-1} + gain c), clipping to
//      +-clip [rad] when clip > 0 (gain, leak and clip start from the calibration's
//      options and may be changed from any thread with set_controller()); optionally
//      loss-of-lock detection: when rms(c) stays above lock_factor times its running
//      level (an exponential average over lock_memory accepted frames) for lock_frames
//      frames in a row, the integrator is reset to 0 (status LockReset) and the loop
//      closes again from flat.
//
// process(frame, commands) writes u_t and returns a status. A frame is refused, with the
// last commands returned and every state (integrator, calibration) left alone, when a
// good pixel is not finite, when its flux over the good pixels is not positive, when
// more than max_saturated of the good pixels reach the saturation level, or when the
// result would not be finite. When NOPE stops on a guard the seed's commands are used
// (status SeedOnly). Nothing on this path throws or allocates.
//
// Reconfiguration without blocking the loop: a new calibration is built (PipelineStages,
// on any thread) and handed over with offer(); the loop thread takes it by an atomic
// pointer exchange at the start of its next frame and parks the old one, which
// collect() frees on the caller's thread. Per-frame records (status, per-stage times,
// NOPE's residual norms, the commands, optionally the frame) go into a preallocated
// telemetry ring drained by another thread (telemetry.hpp).
#pragma once

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "commands_fit.hpp"
#include "fft.hpp"
#include "geometry.hpp"
#include "masks.hpp"
#include "mirror.hpp"
#include "mvm.hpp"
#include "nope.hpp"
#include "pcured.hpp"
#include "pool.hpp"
#include "sensor.hpp"
#include "telemetry.hpp"

namespace fwfs {

/// How a frame ended. Ok and SeedOnly wrote new commands; the others refused the frame.
enum class PipelineStatus : int {
  Ok = 0,              ///< the full chain ran
  SeedOnly = 1,        ///< NOPE stopped on a guard: the seed's commands were integrated
  NonFiniteFrame = 2,  ///< a good pixel was NaN or inf: refused
  NoFlux = 3,          ///< no positive flux over the good pixels (or in the pupil images): refused
  Saturated = 4,       ///< too many saturated good pixels: refused
  NonFiniteResult = 5, ///< the new commands would not be finite: refused
  LockReset = 6,       ///< loss of lock detected: the integrator was reset to 0
};

inline const char* to_string(PipelineStatus s) noexcept {
  switch (s) {
    case PipelineStatus::Ok: return "ok";
    case PipelineStatus::SeedOnly: return "seed_only";
    case PipelineStatus::NonFiniteFrame: return "non_finite_frame";
    case PipelineStatus::NoFlux: return "no_flux";
    case PipelineStatus::Saturated: return "saturated";
    case PipelineStatus::NonFiniteResult: return "non_finite_result";
    case PipelineStatus::LockReset: return "lock_reset";
  }
  return "unknown";
}

/// True when the status refused the frame (the commands and every state were kept).
inline bool refused(PipelineStatus s) noexcept {
  return s == PipelineStatus::NonFiniteFrame || s == PipelineStatus::NoFlux || s == PipelineStatus::Saturated ||
         s == PipelineStatus::NonFiniteResult;
}

/// The seed reconstructor of a pipeline.
enum class SeedKind { MvmFullFrame, MvmSlopes, PCuReD };

inline const char* to_string(SeedKind s) noexcept {
  switch (s) {
    case SeedKind::MvmFullFrame: return "mvm";
    case SeedKind::MvmSlopes: return "mvm-slopes";
    case SeedKind::PCuReD: return "pcured";
  }
  return "unknown";
}

/// The commands fit's solve (commands_fit.hpp): Auto, the pipeline's own precision T
/// (float32 pipelines solve in float: no Strehl cost measured in paired closed loops,
/// README "The commands fit in float32"); double; float (the factor and the arithmetic
/// in float32); float with one step of iterative refinement in double (the double
/// solve's accuracy, but slower than it: measured, not a default).
enum class FitPrecision { Auto, Double, Float, FloatRefined };

inline const char* to_string(FitPrecision p) noexcept {
  switch (p) {
    case FitPrecision::Auto: return "auto";
    case FitPrecision::Double: return "double";
    case FitPrecision::Float: return "float";
    case FitPrecision::FloatRefined: return "float-refined";
  }
  return "unknown";
}

/// Options of a pipeline. All defaults live here.
struct PipelineOptions {
  int iterations = 3;            ///< NOPE iterations per frame (0: the seed alone)
  double alpha = 3.0;            ///< NOPE's Nesterov parameter, >= 3
  double prior = 0.3;            ///< relative weight of the commands fit's Laplacian prior
  double gain = 0.3;             ///< integrator gain
  double leak = 0.0;             ///< integrator leak, in [0, 1]
  double clip = 0.0;             ///< command stroke [rad]: |u| <= clip; 0 = no clipping
  double saturation = 0.0;       ///< raw level at which a pixel is saturated [frame units]; 0 = no check
  double max_saturated = 0.0;    ///< fraction of the good pixels that may be saturated
  int telemetry = 1024;          ///< telemetry records held [frames]
  bool telemetry_frames = false; ///< also record the raw frames
  double lock_factor = 0.0;      ///< loss of lock: the reconstruction's rms above lock_factor x its running level; 0 = off
  int lock_frames = 5;           ///< ... for this many accepted frames in a row [frames]
  int lock_memory = 100;         ///< the running level's averaging length, and the frames before detection starts [frames]
  int threads = 1;               ///< threads one frame is split over (fwfs/pool.hpp): the loop's and threads - 1 spinning workers
  std::vector<int> pin;          ///< the workers' CPUs (threads - 1 values), or empty: not pinned
  FitPrecision fit_precision = FitPrecision::Auto;  ///< the commands fit's solve
};

/// Everything a pipeline is built from: what a calibration file holds.
template <class T>
struct Calibration {
  int n = 0;                         ///< detector grid [pixels]
  std::vector<double> pupil;         ///< n*n amplitude of the model
  MaskSet masks;                     ///< the model's masks, FFT order
  FftOptions fft;                    ///< plans of the model (threads, planner, wisdom)
  int subapertures = 0;              ///< the Fried mirror: subapertures across
  MirrorOptions mirror;              ///< influence, coupling, fit floor, active actuators
  std::vector<double> background;    ///< n*n, subtracted [frame units]; empty = 0
  std::vector<double> flat;          ///< n*n gains the frame is divided by; empty = 1
  std::vector<std::uint8_t> bad_pixels;  ///< n*n, 1 = bad; empty = none
  SeedKind seed = SeedKind::MvmFullFrame;
  std::vector<T> R;                  ///< MVM: actuators x signal length, row-major
  std::vector<T> reference;          ///< MVM: the reference signal
  std::vector<double> taps_x, taps_y;    ///< PCuReD: row and column kernels (odd lengths)
  std::vector<T> reference_x, reference_y;  ///< PCuReD: reference slope maps (pupil box)
  int domains = 1;                   ///< PCuReD: domains per axis
  /// PCuReD: -1 for the taps, else the row-global preprocessing's width w in [0, subapertures - 1],
  /// its operators row_x, row_y packed (PCuReD::row_packed_size(), set_row_operators_packed())
  int row_width = -1;
  std::vector<double> row_x, row_y;  ///< PCuReD row-global: packed operators (x- and y-chords)
  PipelineOptions options;
};

/// One calibration made into running stages: the sensor model with its plans, the
/// mirror, the seed, NOPE, the fit and their buffers. Built on any thread (it plans
/// FFTs and factorises); used by one pipeline's loop thread at a time.
template <class T>
class PipelineStages {
 public:
  explicit PipelineStages(const Calibration<T>& cal)
      : opt_(validated(cal)),
        n_(cal.n),
        nn_(static_cast<std::size_t>(cal.n) * cal.n),
        pupil_(cal.pupil.begin(), cal.pupil.end()),
        weights_(pixel_weights(cal)),
        pool_(opt_.threads > 1 ? std::make_unique<Pool>(opt_.threads, opt_.pin) : nullptr),
        sensor_(cal.n, pupil_.data(), cal.masks, weights_.empty() ? nullptr : weights_.data(), cal.fft, pool_.get()),
        dm_(cal.subapertures, cal.n, pupil_.data(), cal.mirror),
        pre_(nn_),
        scaled_(nn_),
        phi0_(nn_),
        phi_(nn_),
        ref_frame_(nn_) {
    const std::size_t na = static_cast<std::size_t>(dm_.actuators());
    c0_ = AlignedBuffer<T>(na);
    // preprocessing tables
    background_.assign(nn_, T(0));
    inv_flat_.assign(nn_, T(1));
    for (std::size_t i = 0; i < nn_; ++i) {
      if (!cal.background.empty()) background_[i] = static_cast<T>(cal.background[i]);
      if (!cal.flat.empty()) inv_flat_[i] = static_cast<T>(1.0 / cal.flat[i]);
      (cal.bad_pixels.empty() || !cal.bad_pixels[i] ? good_ : bad_).push_back(i);
    }
    if (good_.empty()) throw std::invalid_argument("bad_pixels: every pixel is bad");
    good_vals_ = AlignedBuffer<T>(good_.size());
    const std::size_t pre_blocks = detail::sum_blocks(good_.size());
    pre_partials_.assign(pre_blocks, 0.0);
    pre_finite_.assign(pre_blocks, 1), pre_saturated_.assign(pre_blocks, 0);
    std::vector<T> zero(nn_, T(0));
    sensor_.intensity(zero.data(), ref_frame_.data());
    for (auto i : good_) ref_good_flux_ += ref_frame_[i];
    model_flux_ = ref_good_flux_;  // NOPE's normalisation: the flat model's flux on the good pixels
    // the seed
    if (cal.seed != SeedKind::MvmFullFrame) {
      if (cal.masks.images.empty() || cal.masks.slope_x.empty())
        throw std::invalid_argument("seed: " + std::string(to_string(cal.seed)) +
                                    " needs a sensor with separated pupil images and slope coefficients");
      geometry_ = std::make_unique<ImageGeometry<T>>(cal.n, pupil_.data(), cal.masks.images, cal.masks.slope_x,
                                                     cal.masks.slope_y);
    }
    if (cal.seed == SeedKind::PCuReD) {
      const int rows = geometry_->rows(), cols = geometry_->cols();
      if (rows != cols || rows != cal.subapertures)
        throw std::invalid_argument("subapertures: PCuReD needs one subaperture per pupil pixel of the slope maps (" +
                                    std::to_string(rows) + "), got " + std::to_string(cal.subapertures));
      const std::size_t box = static_cast<std::size_t>(rows) * cols;
      if (cal.reference_x.size() != box || cal.reference_y.size() != box)
        throw std::invalid_argument("reference_x, reference_y: expected " + std::to_string(box) +
                                    " values each (the pupil box)");
      std::vector<int> valid(box, 0);
      for (int p : geometry_->box_pupil_pixels()) valid[static_cast<std::size_t>(p)] = 1;
      pcured_ = std::make_unique<PCuReD<T>>(rows, valid, dm_.active(), cal.taps_x, cal.taps_y, cal.domains);
      if (cal.row_width < -1 || cal.row_width >= rows)
        throw std::invalid_argument("row_width: expected -1 (the taps) or a width in [0, " + std::to_string(rows - 1) +
                                    "], got " + std::to_string(cal.row_width));
      if (cal.row_width >= 0) {
        const std::size_t want_x = pcured_->row_packed_size(cal.row_width, 0);
        const std::size_t want_y = pcured_->row_packed_size(cal.row_width, 1);
        if (cal.row_x.size() != want_x || cal.row_y.size() != want_y)
          throw std::invalid_argument("row_x, row_y: expected " + std::to_string(want_x) + " and " +
                                      std::to_string(want_y) + " packed coefficients (the row-global operators of " +
                                      "this pupil at width " + std::to_string(cal.row_width) + "), got " +
                                      std::to_string(cal.row_x.size()) + " and " + std::to_string(cal.row_y.size()));
        pcured_->set_row_operators_packed(cal.row_width, cal.row_x.data(), cal.row_x.size(), cal.row_y.data(),
                                          cal.row_y.size());
      } else if (!cal.row_x.empty() || !cal.row_y.empty()) {
        throw std::invalid_argument("row_x, row_y: expected none with the taps (row_width = -1)");
      }
      pcured_->set_pool(pool_.get());
      slope_partials_.assign(geometry_->slope_partials(), 0.0);
      ref_x_.assign(cal.reference_x.begin(), cal.reference_x.end());
      ref_y_.assign(cal.reference_y.begin(), cal.reference_y.end());
      sx_ = AlignedBuffer<T>(box);
      sy_ = AlignedBuffer<T>(box);
    } else {
      mvm_ = std::make_unique<MVM<T>>(cal.n, cal.seed == SeedKind::MvmSlopes ? SignalKind::Slopes : SignalKind::FullFrame,
                                      geometry_.get());
      const auto len = static_cast<std::size_t>(mvm_->signal_length());
      if (cal.reference.size() != len || cal.R.size() != na * len)
        throw std::invalid_argument("R, reference: expected a " + std::to_string(na) + " x " + std::to_string(len) +
                                    " reconstructor and " + std::to_string(len) + " reference values, got " +
                                    std::to_string(cal.R.size()) + " and " + std::to_string(cal.reference.size()));
      mvm_->set_reconstructor(cal.R.data(), static_cast<Eigen::Index>(na), cal.reference.data());
    }
    // NOPE and the fit
    if (opt_.iterations > 0) {
      NopeOptions no;
      no.iterations = opt_.iterations;
      no.alpha = opt_.alpha;
      nope_ = std::make_unique<Nope<Sensor<T>>>(sensor_, no);
      const bool in_double = opt_.fit_precision == FitPrecision::Double ||
                             (opt_.fit_precision == FitPrecision::Auto && sizeof(T) == sizeof(double));
      if (in_double)
        fit_ = std::make_unique<CommandsFit<T>>(dm_, opt_.prior);
      else
        fit32_ = std::make_unique<CommandsFit<T, float>>(dm_, opt_.prior,
                                                         opt_.fit_precision == FitPrecision::FloatRefined ? 1 : 0);
    }
  }

  PipelineStages(const PipelineStages&) = delete;
  PipelineStages& operator=(const PipelineStages&) = delete;

  int n() const noexcept { return n_; }
  std::size_t frame_size() const noexcept { return nn_; }
  int actuators() const noexcept { return dm_.actuators(); }
  const PipelineOptions& options() const noexcept { return opt_; }
  const Sensor<T>& sensor() const noexcept { return sensor_; }
  const FriedDM<T>& mirror() const noexcept { return dm_; }
  /// The pool a frame's transforms and pointwise passes are split over (null with
  /// threads = 1).
  Pool* pool() const noexcept { return pool_.get(); }
  /// True when an FFT plan of the model may allocate at execution (pick another N).
  bool fft_may_allocate() const { return sensor_.fft_may_allocate(); }

  /// Stages 1-4: the reconstruction c (actuators() values) of a frame; the record's
  /// status, NOPE figures and times of stages 1-4 are filled in. c is written only when
  /// the status is not a refusal.
  PipelineStatus reconstruct(const T* frame, T* c, TelemetryRecord& rec) noexcept {
    using clock = std::chrono::steady_clock;
    auto t0 = clock::now();
    const PipelineStatus pre = preprocess(frame);
    auto t1 = clock::now();
    rec.ns[static_cast<int>(Stage::Preprocess)] = elapsed(t0, t1);
    if (refused(pre)) return pre;
    // the seed
    PipelineStatus seed = PipelineStatus::Ok;
    if (pcured_) {
      // the slopes with the reference subtracted, then PCuReD, both split over the pool
      if (geometry_->slopes(pre_.data(), sx_.data(), sy_.data(), pool_.get(), slope_partials_.data(), ref_x_.data(),
                            ref_y_.data())) {
        if (pcured_->reconstruct(sx_.data(), sy_.data(), c0_.data()) != PCuReDStatus::Ok)
          seed = PipelineStatus::NonFiniteResult;
      } else {
        seed = PipelineStatus::NoFlux;
      }
    } else {
      const MvmStatus s = mvm_->reconstruct(pre_.data(), c0_.data(), pool_.get());
      if (s == MvmStatus::NonFiniteFrame || s == MvmStatus::NonFiniteResult)
        seed = PipelineStatus::NonFiniteResult;
      else if (s != MvmStatus::Ok)
        seed = PipelineStatus::NoFlux;
    }
    auto t2 = clock::now();
    rec.ns[static_cast<int>(Stage::Seed)] = elapsed(t1, t2);
    if (seed != PipelineStatus::Ok) return seed;
    PipelineStatus status = PipelineStatus::Ok;
    const std::size_t na = static_cast<std::size_t>(dm_.actuators());
    // a frozen (stuck) actuator is not reconstructed: its increment is 0, so the
    // integrator holds it, and the fit leaves it there
    for (std::size_t a = 0; a < na; ++a)
      if (dm_.frozen()[a]) c0_[a] = T(0);
    if (!nope_) {
      std::copy(c0_.data(), c0_.data() + na, c);
      rec.ns[static_cast<int>(Stage::Nope)] = rec.ns[static_cast<int>(Stage::Fit)] = 0;
      return status;
    }
    // NOPE from the seed's mirror phase, on the frame scaled to the model's flux
    dm_.phase(c0_.data(), phi0_.data(), pool_.get());
    const T scale = static_cast<T>(model_flux_ / good_flux_);
    detail::parallel_for(pool_.get(), nn_, detail::kSumBlock, [&](std::size_t b, std::size_t e, int) {
      for (std::size_t i = b; i < e; ++i) scaled_[i] = pre_[i] * scale;
    });
    const NopeReport r = nope_->reconstruct(scaled_.data(), phi0_.data(), phi_.data());
    rec.nope_iterations = r.iterations;
    rec.residual_first = r.residuals > 0 ? r.residual_norms[0] : 0.0;
    rec.residual_last = r.residuals > 0 ? r.residual_norms[r.residuals - 1] : 0.0;
    auto t3 = clock::now();
    rec.ns[static_cast<int>(Stage::Nope)] = elapsed(t2, t3);
    const bool nope_ok = r.status == NopeStatus::Completed || r.status == NopeStatus::Discrepancy ||
                         r.status == NopeStatus::ZeroStep;
    if (nope_ok) {
      if (fit_)
        fit_->fit(phi_.data(), phi0_.data(), c0_.data(), c, pool_.get());
      else
        fit32_->fit(phi_.data(), phi0_.data(), c0_.data(), c, pool_.get());
    } else {
      std::copy(c0_.data(), c0_.data() + na, c);
      status = PipelineStatus::SeedOnly;
    }
    rec.ns[static_cast<int>(Stage::Fit)] = elapsed(t3, clock::now());
    return status;
  }

 private:
  static std::int64_t elapsed(std::chrono::steady_clock::time_point a, std::chrono::steady_clock::time_point b) {
    return std::chrono::duration_cast<std::chrono::nanoseconds>(b - a).count();
  }

  static PipelineOptions validated(const Calibration<T>& cal) {
    const auto& o = cal.options;
    const std::size_t nn = static_cast<std::size_t>(std::max(cal.n, 0)) * std::max(cal.n, 0);
    if (cal.n < 2) throw std::invalid_argument("n: the grid must be >= 2, got " + std::to_string(cal.n));
    if (cal.pupil.size() != nn) throw std::invalid_argument("pupil: expected n*n = " + std::to_string(nn) + " values");
    for (const auto* v : {&cal.background, &cal.flat})
      if (!v->empty() && v->size() != nn)
        throw std::invalid_argument(std::string(v == &cal.background ? "background" : "flat") +
                                    ": expected n*n = " + std::to_string(nn) + " values or none");
    if (!cal.bad_pixels.empty() && cal.bad_pixels.size() != nn)
      throw std::invalid_argument("bad_pixels: expected n*n = " + std::to_string(nn) + " flags or none");
    for (double v : cal.background)
      if (!std::isfinite(v)) throw std::invalid_argument("background: must be finite");
    for (double v : cal.flat)
      if (!(std::isfinite(v) && v > 0)) throw std::invalid_argument("flat: gains must be finite and > 0");
    if (o.iterations < 0 || o.iterations > kMaxNopeIterations)
      throw std::invalid_argument("iterations: must be in [0, " + std::to_string(kMaxNopeIterations) + "]");
    if (!(std::isfinite(o.gain) && o.gain >= 0)) throw std::invalid_argument("gain: must be finite and >= 0");
    if (!(o.leak >= 0 && o.leak <= 1)) throw std::invalid_argument("leak: must be in [0, 1]");
    if (!(std::isfinite(o.clip) && o.clip >= 0)) throw std::invalid_argument("clip: must be finite and >= 0");
    if (!(std::isfinite(o.saturation) && o.saturation >= 0))
      throw std::invalid_argument("saturation: must be finite and >= 0");
    if (!(o.max_saturated >= 0 && o.max_saturated <= 1))
      throw std::invalid_argument("max_saturated: must be a fraction in [0, 1]");
    if (o.telemetry < 1) throw std::invalid_argument("telemetry: must hold at least 1 record");
    if (!(std::isfinite(o.lock_factor) && (o.lock_factor == 0 || o.lock_factor > 1)))
      throw std::invalid_argument("lock_factor: must be 0 (off) or a finite factor > 1");
    if (o.lock_frames < 1) throw std::invalid_argument("lock_frames: must be >= 1");
    if (o.lock_memory < 1) throw std::invalid_argument("lock_memory: must be >= 1");
    if (o.threads < 1 || o.threads > kMaxPoolThreads)
      throw std::invalid_argument("threads: must be in [1, " + std::to_string(kMaxPoolThreads) + "], got " +
                                  std::to_string(o.threads));
    if (!o.pin.empty() && o.pin.size() != static_cast<std::size_t>(o.threads - 1))
      throw std::invalid_argument("pin: expected threads - 1 = " + std::to_string(o.threads - 1) +
                                  " CPU numbers (one per worker) or none, got " + std::to_string(o.pin.size()));
    return o;
  }

  // NOPE's pixel weights: 0 on the bad pixels, 1 elsewhere; none without bad pixels
  static std::vector<T> pixel_weights(const Calibration<T>& cal) {
    if (std::none_of(cal.bad_pixels.begin(), cal.bad_pixels.end(), [](std::uint8_t b) { return b != 0; })) return {};
    std::vector<T> w(static_cast<std::size_t>(cal.n) * cal.n, T(1));
    for (std::size_t i = 0; i < cal.bad_pixels.size(); ++i)
      if (cal.bad_pixels[i]) w[i] = T(0);
    return w;
  }

  // stage 1 into pre_; good_flux_ set. Split over the pool in blocks of kSumBlock good
  // pixels: each block records whether a raw value is not finite, its saturated pixels
  // and the sum of its values (fwfs/reduce.hpp's lanes); the blocks are then read in
  // order, so the statuses and the flux are the same with any pool or none. A frame with
  // a non-finite good pixel is refused before its flux or saturation are looked at.
  PipelineStatus preprocess(const T* frame) noexcept {
    const T level = static_cast<T>(opt_.saturation);
    const std::size_t* good = good_.data();
    const T* bg = background_.data();
    const T* inv_flat = inv_flat_.data();
    T* pre = pre_.data();
    T* vals = good_vals_.data();
    const bool all_good = bad_.empty();
    detail::parallel_for(pool_.get(), good_.size(), detail::kSumBlock, [&](std::size_t b, std::size_t e, int) {
      for (std::size_t b0 = b; b0 < e; b0 += detail::kSumBlock) {
        const std::size_t b1 = std::min(e, b0 + detail::kSumBlock);
        std::uint32_t finite = 1, saturated = 0;
        const std::size_t blk = b0 / detail::kSumBlock;
        if (all_good) {  // good pixel k is pixel k: contiguous, vectorised; the same operations
          for (std::size_t k = b0; k < b1; ++k) {
            const T raw = frame[k];
            finite &= static_cast<std::uint32_t>(raw - raw == T(0));  // false for inf and NaN
            const T v = (raw - bg[k]) * inv_flat[k];
            pre[k] = v;
          }
          if (level > 0)
            for (std::size_t k = b0; k < b1; ++k) saturated += static_cast<std::uint32_t>(frame[k] >= level);
          pre_partials_[blk] = detail::lane_sum(b0, b1, [&](std::size_t k) { return double(pre[k]); });
        } else {
          for (std::size_t k = b0; k < b1; ++k) {
            const T raw = frame[good[k]];
            finite &= static_cast<std::uint32_t>(raw - raw == T(0));
            saturated += static_cast<std::uint32_t>(level > 0 && raw >= level);
            const T v = (raw - bg[good[k]]) * inv_flat[good[k]];
            vals[k] = v;
            pre[good[k]] = v;
          }
          pre_partials_[blk] = detail::lane_sum(b0, b1, [&](std::size_t k) { return double(vals[k]); });
        }
        pre_finite_[blk] = finite, pre_saturated_[blk] = saturated;
      }
    });
    const std::size_t blocks = pre_partials_.size();
    for (std::size_t k = 0; k < blocks; ++k)
      if (!pre_finite_[k]) return PipelineStatus::NonFiniteFrame;
    double flux = 0;
    std::size_t saturated = 0;
    for (std::size_t k = 0; k < blocks; ++k) flux += pre_partials_[k], saturated += pre_saturated_[k];
    if (!(flux > 0) || !std::isfinite(flux)) return PipelineStatus::NoFlux;
    if (level > 0 && static_cast<double>(saturated) > opt_.max_saturated * static_cast<double>(good_.size()))
      return PipelineStatus::Saturated;
    good_flux_ = flux;
    const T s = static_cast<T>(flux / ref_good_flux_);
    for (auto i : bad_) pre_[i] = ref_frame_[i] * s;
    return PipelineStatus::Ok;
  }

  PipelineOptions opt_;
  int n_;
  std::size_t nn_;
  std::vector<T> pupil_, weights_;
  std::unique_ptr<Pool> pool_;  // before the sensor: it outlives the plans that use it
  Sensor<T> sensor_;
  FriedDM<T> dm_;
  std::unique_ptr<ImageGeometry<T>> geometry_;
  std::unique_ptr<MVM<T>> mvm_;
  std::unique_ptr<PCuReD<T>> pcured_;
  std::unique_ptr<Nope<Sensor<T>>> nope_;
  std::unique_ptr<CommandsFit<T>> fit_;            // fit_precision double
  std::unique_ptr<CommandsFit<T, float>> fit32_;   // ... float, float-refined
  AlignedBuffer<T> pre_, scaled_, phi0_, phi_, ref_frame_, c0_, sx_, sy_;
  std::vector<T> background_, inv_flat_, ref_x_, ref_y_;
  std::vector<double> slope_partials_;  // the slopes' block sums (ImageGeometry::slope_partials())
  // preprocessing: the good pixels' values in order, and per block of kSumBlock of them
  // the sum, "every raw value finite" and the saturated count
  AlignedBuffer<T> good_vals_;
  std::vector<double> pre_partials_;
  std::vector<std::uint32_t> pre_finite_, pre_saturated_;
  std::vector<std::size_t> good_, bad_;
  double ref_good_flux_ = 0, model_flux_ = 0, good_flux_ = 1;
};

template <class T>
class Pipeline {
 public:
  explicit Pipeline(const Calibration<T>& cal) : Pipeline(std::make_unique<PipelineStages<T>>(cal)) {}

  explicit Pipeline(std::unique_ptr<PipelineStages<T>> stages)
      : current_(std::move(stages)),
        nn_(current_->frame_size()),
        na_(static_cast<std::size_t>(current_->actuators())),
        u_(na_),
        next_(na_),
        telemetry_(static_cast<std::size_t>(current_->options().telemetry), na_,
                   current_->options().telemetry_frames ? nn_ : 0) {
    const auto& o = current_->options();
    set_controller(o.gain, o.leak, o.clip);
  }

  Pipeline(const Pipeline&) = delete;
  Pipeline& operator=(const Pipeline&) = delete;
  ~Pipeline() {
    delete pending_.exchange(nullptr);
    delete retired_.exchange(nullptr);
  }

  std::size_t frame_size() const noexcept { return nn_; }
  int actuators() const noexcept { return static_cast<int>(na_); }
  /// The stages in use (valid on the loop thread between frames).
  const PipelineStages<T>& stages() const noexcept { return *current_; }
  /// The last commands written (actuators() values).
  const T* commands() const noexcept { return u_.data(); }
  /// Frames processed since construction (refused ones included).
  std::uint64_t frames() const noexcept { return frames_; }
  TelemetryRing<T>& telemetry() noexcept { return telemetry_; }
  /// The record of the last frame (read on the loop thread).
  const TelemetryRecord& last_record() const noexcept { return last_; }

  /// New controller parameters (gain >= 0, leak in [0, 1], clip >= 0 [rad], 0 = no
  /// clipping), from any thread: the loop reads them at its next frame. False (nothing
  /// changed) for values out of range.
  bool set_controller(double gain, double leak, double clip) noexcept {
    if (!(std::isfinite(gain) && gain >= 0 && leak >= 0 && leak <= 1 && std::isfinite(clip) && clip >= 0))
      return false;
    gain_.store(gain, std::memory_order_relaxed);
    leak_.store(leak, std::memory_order_relaxed);
    clip_.store(clip, std::memory_order_relaxed);
    return true;
  }
  double gain() const noexcept { return gain_.load(std::memory_order_relaxed); }
  double leak() const noexcept { return leak_.load(std::memory_order_relaxed); }
  double clip() const noexcept { return clip_.load(std::memory_order_relaxed); }

  /// Zeroes the integrator and the loss-of-lock detector's state (call from the loop
  /// thread, between frames).
  void reset() noexcept {
    std::fill(u_.data(), u_.data() + na_, T(0));
    level_ = 0;
    level_frames_ = above_ = 0;
  }

  /// Sets the integrator's state to `commands` (actuators() values; call from the loop
  /// thread, between frames, e.g. right after a new calibration was taken: the state
  /// projected on what the new calibration senses). False, and nothing changed, when a
  /// value is not finite.
  bool set_commands(const T* commands) noexcept {
    for (std::size_t a = 0; a < na_; ++a)
      if (!std::isfinite(commands[a])) return false;
    std::copy(commands, commands + na_, u_.data());
    return true;
  }

  /// One frame (frame_size() values) in, the commands (actuators() values) out: the
  /// integrator's new state, or the last commands when the frame is refused.
  PipelineStatus process(const T* frame, T* commands) noexcept {
    using clock = std::chrono::steady_clock;
    const auto start = clock::now();
    take_pending();
    TelemetryRecord rec;
    rec.frame = frames_++;
    PipelineStatus status = current_->reconstruct(frame, next_.data(), rec);
    const auto t4 = clock::now();
    if (!refused(status) && lock_lost()) {
      std::fill(u_.data(), u_.data() + na_, T(0));
      status = PipelineStatus::LockReset;
    } else if (!refused(status)) {
      // the controller, into a scratch vector first: a non-finite result changes nothing
      const T keep = static_cast<T>(1.0 - leak()), g = static_cast<T>(gain()), clip = static_cast<T>(this->clip());
      double bad = 0;
      for (std::size_t a = 0; a < na_; ++a) {
        T v = keep * u_[a] + g * next_[a];
        if (clip > 0) v = std::min(clip, std::max(-clip, v));
        next_[a] = v;
        bad += double(v - v);
      }
      if (bad == 0.0)
        std::copy(next_.data(), next_.data() + na_, u_.data());
      else
        status = PipelineStatus::NonFiniteResult;
    }
    std::copy(u_.data(), u_.data() + na_, commands);
    const auto end = clock::now();
    rec.status = static_cast<int>(status);
    rec.ns[static_cast<int>(Stage::Control)] = std::chrono::duration_cast<std::chrono::nanoseconds>(end - t4).count();
    rec.ns[static_cast<int>(Stage::Total)] = std::chrono::duration_cast<std::chrono::nanoseconds>(end - start).count();
    telemetry_.push(rec, u_.data(), frame);
    last_ = rec;
    return status;
  }

  // ---- reconfiguration, from another thread ----
  /// Hands new stages to the loop, which takes them at its next frame. False (nothing
  /// taken) when their frame size or actuator count differs from this pipeline's. A
  /// calibration offered earlier and not yet taken is replaced and freed here.
  bool offer(std::unique_ptr<PipelineStages<T>> next) {
    if (!next || next->frame_size() != nn_ || static_cast<std::size_t>(next->actuators()) != na_) return false;
    collect();
    delete pending_.exchange(next.release(), std::memory_order_acq_rel);
    return true;
  }
  /// Frees the stages the loop has retired (call from the thread that offers).
  /// Returns how many were freed (0 or 1).
  int collect() {
    PipelineStages<T>* old = retired_.exchange(nullptr, std::memory_order_acq_rel);
    delete old;
    return old ? 1 : 0;
  }
  /// True while an offered calibration waits for the loop.
  bool pending() const noexcept { return pending_.load(std::memory_order_acquire) != nullptr; }

 private:
  // the loss-of-lock detector on the reconstruction next_ of an accepted frame: true
  // when its rms has stayed above lock_factor x the running level for lock_frames frames
  bool lock_lost() noexcept {
    const auto& o = current_->options();
    if (!(o.lock_factor > 0)) return false;
    double ss = 0;
    for (std::size_t a = 0; a < na_; ++a) ss += double(next_[a]) * next_[a];
    const double r = std::sqrt(ss / static_cast<double>(na_));
    if (!std::isfinite(r)) return false;  // the controller refuses it next
    const bool high = level_frames_ >= o.lock_memory && r > o.lock_factor * level_;
    if (high) {
      if (++above_ >= o.lock_frames) {
        above_ = 0;
        return true;
      }
      return false;  // the running level follows the normal frames only
    }
    above_ = 0;
    level_frames_ = std::min(level_frames_ + 1, o.lock_memory);
    level_ += (r - level_) / static_cast<double>(level_frames_);
    return false;
  }

  // at a frame boundary, on the loop thread: take offered stages if the retired slot is
  // free (else keep the current ones until collect() has run)
  void take_pending() noexcept {
    if (!pending_.load(std::memory_order_acquire) || retired_.load(std::memory_order_acquire)) return;
    PipelineStages<T>* next = pending_.exchange(nullptr, std::memory_order_acq_rel);
    if (!next) return;
    retired_.store(current_.release(), std::memory_order_release);
    current_.reset(next);
  }

  std::unique_ptr<PipelineStages<T>> current_;
  std::size_t nn_, na_;
  AlignedBuffer<T> u_, next_;
  TelemetryRing<T> telemetry_;
  std::uint64_t frames_ = 0;
  TelemetryRecord last_;
  double level_ = 0;              // loss of lock: the running rms of the reconstruction
  int level_frames_ = 0, above_ = 0;
  std::atomic<double> gain_{0}, leak_{0}, clip_{0};
  std::atomic<PipelineStages<T>*> pending_{nullptr};
  std::atomic<PipelineStages<T>*> retired_{nullptr};
};

}  // namespace fwfs
