// The C API of the real-time pipeline (cpp/include/fwfs_rt.h): a float32 fwfs::Pipeline
// behind an opaque pointer, loaded from a FITS calibration file (fwfs::load_calibration).
//
// No exception crosses into C: the functions that can throw (load, reload, collect, free)
// run their work inside guarded(), which turns any exception into a return value and a
// message; the others call only noexcept members. Messages go to a thread-local string
// that only failures write (errno style): the success path of fwfs_pipeline_process()
// never touches it, so the first use of the thread-local (which may allocate to register
// its destructor) never happens on the loop unless the loop passes a NULL pointer.
// Every message is built inside a try block: running out of memory for a message keeps
// the previous one rather than terminating.
#include "fwfs_rt.h"

#include <fwfs/calibration_file.hpp>
#include <fwfs/pipeline.hpp>

#include <climits>
#include <cmath>
#include <cstdio>
#include <exception>
#include <initializer_list>
#include <memory>
#include <new>
#include <stdexcept>
#include <string>
#include <vector>

static_assert(FWFS_OK == static_cast<int>(fwfs::PipelineStatus::Ok) &&
                  FWFS_SEED_ONLY == static_cast<int>(fwfs::PipelineStatus::SeedOnly) &&
                  FWFS_NON_FINITE_FRAME == static_cast<int>(fwfs::PipelineStatus::NonFiniteFrame) &&
                  FWFS_NO_FLUX == static_cast<int>(fwfs::PipelineStatus::NoFlux) &&
                  FWFS_SATURATED == static_cast<int>(fwfs::PipelineStatus::Saturated) &&
                  FWFS_NON_FINITE_RESULT == static_cast<int>(fwfs::PipelineStatus::NonFiniteResult) &&
                  FWFS_LOCK_RESET == static_cast<int>(fwfs::PipelineStatus::LockReset),
              "the C API's status codes are the pipeline's");
static_assert(FWFS_STAGES == fwfs::kStages && FWFS_STAGE_PREPROCESS == static_cast<int>(fwfs::Stage::Preprocess) &&
                  FWFS_STAGE_SEED == static_cast<int>(fwfs::Stage::Seed) &&
                  FWFS_STAGE_NOPE == static_cast<int>(fwfs::Stage::Nope) &&
                  FWFS_STAGE_FIT == static_cast<int>(fwfs::Stage::Fit) &&
                  FWFS_STAGE_CONTROL == static_cast<int>(fwfs::Stage::Control) &&
                  FWFS_STAGE_TOTAL == static_cast<int>(fwfs::Stage::Total),
              "the C API's stages are the pipeline's");

#ifndef FWFS_RT_VERSION
#error "FWFS_RT_VERSION (the project version, a string) is defined by the build (CMakeLists.txt)"
#endif

struct fwfs_pipeline {
  std::unique_ptr<fwfs::Pipeline<float>> pipeline;
  // the threads a frame is split over and the workers' CPUs (fwfs_pipeline_load_threads),
  // applied to every calibration loaded: the machine's settings, not the file's
  int threads = 1;
  std::vector<int> pin;
  // where fwfs_pipeline_telemetry_pop() puts a record's commands when the caller passes
  // NULL (the ring always copies them out); used by the one reader thread only
  std::vector<float> scratch_commands;
};

namespace {

thread_local std::string g_error;

// The message of a failed call: the pieces concatenated. Never throws.
void set_error(std::initializer_list<const char*> pieces) noexcept {
  try {
    std::string m;
    for (const char* s : pieces) m += s ? s : "(null)";
    g_error.swap(m);
  } catch (...) {  // out of memory for the message itself: keep the previous one
  }
}

// Runs f, turning any exception into a message and the return value `failed`.
template <class R, class F>
R guarded(const char* where, R failed, F&& f) noexcept {
  try {
    return f();
  } catch (const std::bad_alloc&) {
    set_error({where, ": out of memory"});
  } catch (const std::exception& e) {
    set_error({where, ": ", e.what()});
  } catch (...) {
    set_error({where, ": unknown error"});
  }
  return failed;
}

// True (with a message naming the argument) when p is NULL.
bool null_argument(const char* where, const void* p, const char* name) noexcept {
  if (p) return false;
  set_error({where, ": ", name, " is NULL; expected a valid pointer"});
  return true;
}

// Builds what a loaded calibration describes (a Pipeline or PipelineStages); a
// calibration the pipeline refuses (std::invalid_argument naming the field: a pupil
// without light, pupil images that overlap; std::runtime_error: a mirror whose fit cannot
// be factorised, ...) or that needs more memory than there is is reported with the
// file's name (should that message itself not fit in memory, guarded() reports "out of
// memory").
template <class Built>
std::unique_ptr<Built> build(const char* path, const fwfs::Calibration<float>& cal) {
  try {
    return std::make_unique<Built>(cal);
  } catch (const std::bad_alloc&) {
    throw std::runtime_error(std::string("calibration file '") + path + "': out of memory building the pipeline");
  } catch (const std::exception& e) {
    throw std::runtime_error(std::string("calibration file '") + path + "': refused by the pipeline: " + e.what());
  }
}

// "%.17g" of a double, for messages.
struct Number {
  char text[32];
  explicit Number(double v) noexcept { std::snprintf(text, sizeof text, "%.17g", v); }
};

}  // namespace

extern "C" {

const char* fwfs_version(void) { return FWFS_RT_VERSION; }

const char* fwfs_last_error(void) {
  // c_str() of a std::string never throws; the string lives as long as the thread
  return g_error.c_str();
}

const char* fwfs_status_name(int status) {
  if (status == FWFS_ERROR_ARGUMENT) return "error_argument";
  if (status < FWFS_OK || status > FWFS_LOCK_RESET) return "unknown";
  return fwfs::to_string(static_cast<fwfs::PipelineStatus>(status));
}

fwfs_pipeline* fwfs_pipeline_load(const char* path) { return fwfs_pipeline_load_threads(path, 1, nullptr, 0); }

fwfs_pipeline* fwfs_pipeline_load_threads(const char* path, int threads, const int* pin, int npin) {
  static const char where[] = "fwfs_pipeline_load";
  if (null_argument(where, path, "path")) return nullptr;
  if (threads < 1 || threads > fwfs::kMaxPoolThreads) {
    set_error({where, ": threads must be in [1, ", std::to_string(fwfs::kMaxPoolThreads).c_str(), "], got ",
               std::to_string(threads).c_str()});
    return nullptr;
  }
  if (npin != 0 && (npin != threads - 1 || !pin)) {
    set_error({where, ": pin must be NULL with npin = 0, or threads - 1 = ", std::to_string(threads - 1).c_str(),
               " CPU numbers (npin = ", std::to_string(npin).c_str(), ")"});
    return nullptr;
  }
  return guarded(where, static_cast<fwfs_pipeline*>(nullptr), [&]() -> fwfs_pipeline* {
    auto cal = fwfs::load_calibration<float>(path);
    auto p = std::make_unique<fwfs_pipeline>();
    p->threads = threads;
    if (npin > 0) p->pin.assign(pin, pin + npin);
    cal.options.threads = p->threads, cal.options.pin = p->pin;
    p->pipeline = build<fwfs::Pipeline<float>>(path, cal);
    if (p->pipeline->frame_size() > static_cast<std::size_t>(INT_MAX)) {
      set_error({where, ": ", path, ": the frame (N*N values) is too large for the C API's int sizes"});
      return nullptr;
    }
    p->scratch_commands.resize(static_cast<std::size_t>(p->pipeline->actuators()));
    return p.release();
  });
}

void fwfs_pipeline_free(fwfs_pipeline* p) {
  // the destructors free memory and FFTW plans; nothing in them is expected to throw
  guarded("fwfs_pipeline_free", 0, [&] {
    delete p;
    return 0;
  });
}

int fwfs_pipeline_frame_size(const fwfs_pipeline* p) {
  if (null_argument("fwfs_pipeline_frame_size", p, "pipeline")) return FWFS_ERROR_ARGUMENT;
  return static_cast<int>(p->pipeline->frame_size());
}

int fwfs_pipeline_actuators(const fwfs_pipeline* p) {
  if (null_argument("fwfs_pipeline_actuators", p, "pipeline")) return FWFS_ERROR_ARGUMENT;
  return p->pipeline->actuators();
}

int fwfs_pipeline_fft_may_allocate(const fwfs_pipeline* p) {
  static const char where[] = "fwfs_pipeline_fft_may_allocate";
  if (null_argument(where, p, "pipeline")) return FWFS_ERROR_ARGUMENT;
  return guarded(where, int{FWFS_ERROR_ARGUMENT}, [&] { return p->pipeline->stages().fft_may_allocate() ? 1 : 0; });
}

int fwfs_pipeline_process(fwfs_pipeline* p, const float* frame, float* commands) {
  static const char where[] = "fwfs_pipeline_process";
  if (null_argument(where, p, "pipeline") || null_argument(where, frame, "frame") ||
      null_argument(where, commands, "commands"))
    return FWFS_ERROR_ARGUMENT;
  return static_cast<int>(p->pipeline->process(frame, commands));  // noexcept
}

int fwfs_pipeline_reset(fwfs_pipeline* p) {
  if (null_argument("fwfs_pipeline_reset", p, "pipeline")) return FWFS_ERROR_ARGUMENT;
  p->pipeline->reset();
  return 0;
}

int fwfs_pipeline_set_controller(fwfs_pipeline* p, double gain, double leak, double clip) {
  static const char where[] = "fwfs_pipeline_set_controller";
  if (null_argument(where, p, "pipeline")) return FWFS_ERROR_ARGUMENT;
  const char* bad = nullptr;
  const char* expected = nullptr;
  double value = 0;
  if (!(std::isfinite(gain) && gain >= 0))
    bad = "gain", expected = "a finite value >= 0", value = gain;
  else if (!(leak >= 0 && leak <= 1))
    bad = "leak", expected = "a value in [0, 1]", value = leak;
  else if (!(std::isfinite(clip) && clip >= 0))
    bad = "clip", expected = "a finite stroke >= 0 [rad] (0: no clipping)", value = clip;
  if (bad || !p->pipeline->set_controller(gain, leak, clip)) {
    const Number got(value);
    set_error({where, ": ", bad ? bad : "gain, leak, clip", ": expected ", expected ? expected : "values in range",
               ", got ", got.text});
    return FWFS_ERROR_ARGUMENT;
  }
  return 0;
}

int fwfs_pipeline_controller(const fwfs_pipeline* p, double* gain, double* leak, double* clip) {
  if (null_argument("fwfs_pipeline_controller", p, "pipeline")) return FWFS_ERROR_ARGUMENT;
  if (gain) *gain = p->pipeline->gain();
  if (leak) *leak = p->pipeline->leak();
  if (clip) *clip = p->pipeline->clip();
  return 0;
}

int fwfs_pipeline_reload(fwfs_pipeline* p, const char* path) {
  static const char where[] = "fwfs_pipeline_reload";
  if (null_argument(where, p, "pipeline") || null_argument(where, path, "path")) return FWFS_ERROR_ARGUMENT;
  return guarded(where, -1, [&] {
    auto cal = fwfs::load_calibration<float>(path);
    cal.options.threads = p->threads, cal.options.pin = p->pin;  // the loaded pipeline's
    auto stages = build<fwfs::PipelineStages<float>>(path, cal);
    const auto& run = *p->pipeline;
    if (stages->frame_size() != run.frame_size() || stages->actuators() != run.actuators()) {
      const std::string got = std::to_string(stages->frame_size()) + " pixels and " +
                              std::to_string(stages->actuators()) + " actuators";
      const std::string want = std::to_string(run.frame_size()) + " pixels and " +
                               std::to_string(run.actuators()) + " actuators";
      set_error({where, ": ", path, ": expected a calibration with the running pipeline's ", want.c_str(),
                 " (frame size and actuator count), got ", got.c_str()});
      return -1;
    }
    p->pipeline->offer(std::move(stages));  // sizes checked above: always taken
    return 0;
  });
}

int fwfs_pipeline_collect(fwfs_pipeline* p) {
  static const char where[] = "fwfs_pipeline_collect";
  if (null_argument(where, p, "pipeline")) return -1;
  return guarded(where, -1, [&] { return p->pipeline->collect(); });
}

int fwfs_pipeline_pending(const fwfs_pipeline* p) {
  if (null_argument("fwfs_pipeline_pending", p, "pipeline")) return -1;
  return p->pipeline->pending() ? 1 : 0;
}

int fwfs_pipeline_telemetry_pop(fwfs_pipeline* p, fwfs_telemetry_record* record, float* commands, float* frame) {
  static const char where[] = "fwfs_pipeline_telemetry_pop";
  if (null_argument(where, p, "pipeline") || null_argument(where, record, "record")) return -1;
  fwfs::TelemetryRecord r;
  if (!p->pipeline->telemetry().pop(r, commands ? commands : p->scratch_commands.data(), frame)) return 0;
  record->frame = r.frame;
  record->status = r.status;
  record->nope_iterations = r.nope_iterations;
  record->residual_first = r.residual_first;
  record->residual_last = r.residual_last;
  for (int k = 0; k < FWFS_STAGES; ++k) record->ns[k] = r.ns[k];
  return 1;
}

int fwfs_pipeline_telemetry_capacity(const fwfs_pipeline* p) {
  if (null_argument("fwfs_pipeline_telemetry_capacity", p, "pipeline")) return FWFS_ERROR_ARGUMENT;
  // the capacity comes from the file's TELEMTRY, an int
  return static_cast<int>(const_cast<fwfs_pipeline*>(p)->pipeline->telemetry().capacity());
}

int fwfs_pipeline_telemetry_frames(const fwfs_pipeline* p) {
  if (null_argument("fwfs_pipeline_telemetry_frames", p, "pipeline")) return FWFS_ERROR_ARGUMENT;
  return const_cast<fwfs_pipeline*>(p)->pipeline->telemetry().frame_values() > 0 ? 1 : 0;
}

uint64_t fwfs_pipeline_telemetry_dropped(const fwfs_pipeline* p) {
  if (null_argument("fwfs_pipeline_telemetry_dropped", p, "pipeline")) return 0;
  // telemetry() is the ring's only accessor and is not const; dropped() only reads
  return const_cast<fwfs_pipeline*>(p)->pipeline->telemetry().dropped();
}

}  // extern "C"
