// fwfs/telemetry.hpp -- a preallocated single-producer single-consumer ring of
// per-frame records (frame counter, status, per-stage times, NOPE's residual norms,
// the commands and optionally the frame), written by the real-time loop and drained by
// another thread. The writer never waits: when the ring is full the record is dropped
// and counted. Neither side allocates or locks after construction.
#pragma once

#include <atomic>
#include <cstddef>
#include <cstdint>
#include <stdexcept>
#include <string>

#include "fft.hpp"

namespace fwfs {

/// The stages of a pipeline frame, in order, as indices into TelemetryRecord::ns.
enum class Stage : int { Preprocess = 0, Seed = 1, Nope = 2, Fit = 3, Control = 4, Total = 5 };
inline constexpr int kStages = 6;

inline const char* to_string(Stage s) noexcept {
  switch (s) {
    case Stage::Preprocess: return "preprocess";
    case Stage::Seed: return "seed";
    case Stage::Nope: return "nope";
    case Stage::Fit: return "fit";
    case Stage::Control: return "control";
    case Stage::Total: return "total";
  }
  return "unknown";
}

/// The fixed part of a record; the commands (and the frame) follow in the ring's arrays.
struct TelemetryRecord {
  std::uint64_t frame = 0;         ///< frame counter since construction (every call, refused or not)
  int status = 0;                  ///< the frame's PipelineStatus
  int nope_iterations = 0;         ///< NOPE updates applied
  double residual_first = 0;       ///< ||s - I(psi_0)||_W [model units] (0 without NOPE)
  double residual_last = 0;        ///< the last evaluated residual norm
  std::int64_t ns[kStages] = {};   ///< per-stage wall times [ns] (Stage order)
};

template <class T>
class TelemetryRing {
 public:
  /// capacity: records held (>= 1); actuators: commands per record; frame_values: frame
  /// pixels per record (0: no frames).
  TelemetryRing(std::size_t capacity, std::size_t actuators, std::size_t frame_values)
      : cap_(capacity), na_(actuators), nf_(frame_values), records_(capacity), commands_(capacity * actuators),
        frames_(capacity * frame_values) {
    if (capacity < 1) throw std::invalid_argument("telemetry: capacity must be >= 1");
  }
  TelemetryRing(const TelemetryRing&) = delete;
  TelemetryRing& operator=(const TelemetryRing&) = delete;

  std::size_t capacity() const noexcept { return cap_; }
  std::size_t actuators() const noexcept { return na_; }
  std::size_t frame_values() const noexcept { return nf_; }
  /// Records dropped because the ring was full (the reader was too slow).
  std::uint64_t dropped() const noexcept { return dropped_.load(std::memory_order_relaxed); }
  /// Records written and not yet read.
  std::size_t available() const noexcept {
    return static_cast<std::size_t>(head_.load(std::memory_order_acquire) - tail_.load(std::memory_order_relaxed));
  }

  // ---- the writer (the loop thread) ----
  /// Writes one record with its commands (actuators() values) and frame (frame_values()
  /// values, or nullptr); drops it when the ring is full. Never blocks.
  void push(const TelemetryRecord& r, const T* commands, const T* frame) noexcept {
    const std::uint64_t h = head_.load(std::memory_order_relaxed);
    if (h - tail_.load(std::memory_order_acquire) >= cap_) {
      dropped_.fetch_add(1, std::memory_order_relaxed);
      return;
    }
    const std::size_t slot = static_cast<std::size_t>(h % cap_);
    records_[slot] = r;
    T* c = commands_.data() + slot * na_;
    for (std::size_t i = 0; i < na_; ++i) c[i] = commands[i];
    if (nf_) {
      T* f = frames_.data() + slot * nf_;
      for (std::size_t i = 0; i < nf_; ++i) f[i] = frame ? frame[i] : T(0);
    }
    head_.store(h + 1, std::memory_order_release);
  }

  // ---- the reader (one other thread) ----
  /// Reads the oldest unread record into r, its commands into commands (actuators()
  /// values) and, when frame is given, its frame; false when none is waiting.
  bool pop(TelemetryRecord& r, T* commands, T* frame) noexcept {
    const std::uint64_t t = tail_.load(std::memory_order_relaxed);
    if (t == head_.load(std::memory_order_acquire)) return false;
    const std::size_t slot = static_cast<std::size_t>(t % cap_);
    r = records_[slot];
    const T* c = commands_.data() + slot * na_;
    for (std::size_t i = 0; i < na_; ++i) commands[i] = c[i];
    if (frame && nf_) {
      const T* f = frames_.data() + slot * nf_;
      for (std::size_t i = 0; i < nf_; ++i) frame[i] = f[i];
    }
    tail_.store(t + 1, std::memory_order_release);
    return true;
  }

 private:
  std::size_t cap_, na_, nf_;
  AlignedBuffer<TelemetryRecord> records_;
  AlignedBuffer<T> commands_, frames_;
  alignas(64) std::atomic<std::uint64_t> head_{0};
  alignas(64) std::atomic<std::uint64_t> tail_{0};
  alignas(64) std::atomic<std::uint64_t> dropped_{0};
};

}  // namespace fwfs
