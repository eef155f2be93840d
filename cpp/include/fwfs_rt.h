/* fwfs_rt.h -- the C API of the fwfs_rt real-time pipeline (C99; CMake target fwfs_rt::c,
 * the shared library libfwfs_rt).
 *
 * A pipeline is loaded from a calibration file (FITS, docs/calibration_file.md) and then
 * turns detector frames into mirror commands, one call per frame:
 *
 *     fwfs_pipeline* p = fwfs_pipeline_load("pipeline.fits");
 *     if (!p) { fprintf(stderr, "%s\n", fwfs_last_error()); return 1; }
 *     float* frame = malloc(sizeof(float) * fwfs_pipeline_frame_size(p));
 *     float* commands = malloc(sizeof(float) * fwfs_pipeline_actuators(p));
 *     for (;;) {
 *       ... fill frame (N*N floats, row-major, raw detector values) ...
 *       int status = fwfs_pipeline_process(p, frame, commands);   (FWFS_OK = 0)
 *       ... send commands (actuators floats [rad]) to the mirror ...
 *     }
 *     fwfs_pipeline_free(p);
 *
 * The pipeline is float32 whatever the file's DTYPE (R and the references are converted
 * when loaded).
 *
 * Threads. fwfs_pipeline_process() and fwfs_pipeline_reset() belong to one thread, the
 * loop's. fwfs_pipeline_process() neither allocates, locks nor waits (provided its FFT
 * plans do not allocate: fwfs_pipeline_fft_may_allocate()); a refused frame (status
 * FWFS_NON_FINITE_FRAME to FWFS_NON_FINITE_RESULT) returns the last commands and leaves
 * every state alone.
 * fwfs_pipeline_set_controller() may be called from any thread. fwfs_pipeline_reload()
 * and fwfs_pipeline_collect() belong to one other thread (they plan FFTs, allocate and
 * free), fwfs_pipeline_telemetry_pop() to one reader thread; fwfs_pipeline_load() and
 * fwfs_pipeline_free() run before and after the loop.
 *
 * Errors. No C++ exception crosses this interface: every failure is a return value (NULL,
 * -1 or FWFS_ERROR_ARGUMENT, which is -1), and the failing call leaves a message naming the
 * function, the argument or file and what was expected in fwfs_last_error(). The message
 * is per thread and stays until the next failure on that thread: calls that succeed leave
 * it alone (as errno), so the real-time call never touches it unless given a NULL pointer.
 */
#ifndef FWFS_RT_H
#define FWFS_RT_H

#include <stdint.h>

/* The library is built with hidden symbols; only the functions below are exported. */
#if defined(__GNUC__) || defined(__clang__)
#define FWFS_RT_API __attribute__((visibility("default")))
#else
#define FWFS_RT_API
#endif

#ifdef __cplusplus
extern "C" {
#endif

/* Frame statuses, as fwfs_pipeline_process() returns them. */
enum {
  FWFS_OK = 0,                  /* the full chain ran */
  FWFS_SEED_ONLY = 1,           /* NOPE stopped on a guard: the seed's commands were integrated */
  FWFS_NON_FINITE_FRAME = 2,    /* refused: a good pixel was NaN or inf */
  FWFS_NO_FLUX = 3,             /* refused: no positive flux over the good pixels */
  FWFS_SATURATED = 4,           /* refused: too many saturated good pixels */
  FWFS_NON_FINITE_RESULT = 5,   /* refused: the new commands would not be finite */
  FWFS_LOCK_RESET = 6,          /* loss of lock detected: the integrator was reset, commands 0 */
  FWFS_ERROR_ARGUMENT = -1      /* a NULL pointer or a value out of range: nothing done */
};

/* The stages of a frame, in the order of fwfs_telemetry_record.ns. */
enum { FWFS_STAGE_PREPROCESS, FWFS_STAGE_SEED, FWFS_STAGE_NOPE, FWFS_STAGE_FIT, FWFS_STAGE_CONTROL,
       FWFS_STAGE_TOTAL, FWFS_STAGES };

typedef struct fwfs_pipeline fwfs_pipeline;

/* One frame's telemetry record. */
typedef struct {
  uint64_t frame;           /* frame counter since the pipeline was loaded (refused frames count) */
  int32_t status;           /* the frame's status (FWFS_OK, ...) */
  int32_t nope_iterations;  /* NOPE updates applied */
  double residual_first;    /* NOPE's first residual norm [model units] (0 without NOPE) */
  double residual_last;     /* NOPE's last residual norm [model units] */
  int64_t ns[FWFS_STAGES];  /* per-stage wall times [ns], FWFS_STAGE_* order */
} fwfs_telemetry_record;

/* The library's version, "major.minor.patch" (the fwfs_rt project's version). */
FWFS_RT_API const char* fwfs_version(void);

/* The message of this thread's last failed call, or "" when none failed (never NULL).
 * The text stays valid until the next failure on this thread. */
FWFS_RT_API const char* fwfs_last_error(void);

/* A status code's name: "ok", "seed_only", "non_finite_frame", "no_flux", "saturated",
 * "non_finite_result", "error_argument" (-1), or "unknown" (never NULL). */
FWFS_RT_API const char* fwfs_status_name(int status);

/* Loads a float32 pipeline from a calibration file and builds it (FFT plans, the seed,
 * NOPE, the commands fit, the telemetry ring). NULL on failure: a NULL path, a file that
 * is missing, damaged or refused (the message names the file and what is wrong). */
FWFS_RT_API fwfs_pipeline* fwfs_pipeline_load(const char* path);

/* The same, one frame split over `threads` threads (>= 1; fwfs/pool.hpp): the calling
 * thread of fwfs_pipeline_process() and threads - 1 workers started here, which spin
 * between frames (a core each while frames come every 2 ms or faster, then yield, then
 * sleep after 50 ms idle). pin: NULL (npin = 0), or threads - 1 CPU numbers, worker k
 * pinned to pin[k] (Linux); the calling thread is the caller's to pin. Reloaded
 * calibrations keep these settings. NULL on failure, as fwfs_pipeline_load(); out-of-range
 * threads or pins are named in fwfs_last_error(). fwfs_pipeline_load(path) is
 * fwfs_pipeline_load_threads(path, 1, NULL, 0). */
FWFS_RT_API fwfs_pipeline* fwfs_pipeline_load_threads(const char* path, int threads, const int* pin, int npin);

/* Frees a pipeline and any calibration offered to it; NULL is allowed. */
FWFS_RT_API void fwfs_pipeline_free(fwfs_pipeline* p);

/* The frame size N*N [floats] and the actuator count = command length [floats];
 * FWFS_ERROR_ARGUMENT for a NULL pipeline. */
FWFS_RT_API int fwfs_pipeline_frame_size(const fwfs_pipeline* p);
FWFS_RT_API int fwfs_pipeline_actuators(const fwfs_pipeline* p);

/* 1 when an FFT plan of the running calibration may allocate when executed (FFTW picked
 * a buffered or generic solver: fwfs_pipeline_process() is then not allocation-free;
 * pick another grid N or planner), 0 when not, FWFS_ERROR_ARGUMENT for a NULL pipeline.
 * It reads the running calibration: call it from the loop thread between frames, or
 * while no reload is pending. */
FWFS_RT_API int fwfs_pipeline_fft_may_allocate(const fwfs_pipeline* p);

/* The real-time call: one frame (frame_size floats, row-major, raw detector values
 * [frame units]) in, the commands (actuators floats [rad]) out: the integrator's new
 * state, or the last commands when the frame is refused. Returns the frame's status
 * (FWFS_OK, ...), or FWFS_ERROR_ARGUMENT when p, frame or commands is NULL (nothing done).
 * A calibration offered by fwfs_pipeline_reload() is taken at the start of this call. */
FWFS_RT_API int fwfs_pipeline_process(fwfs_pipeline* p, const float* frame, float* commands);

/* Zeroes the integrator (from the loop thread, between frames). 0, or FWFS_ERROR_ARGUMENT. */
FWFS_RT_API int fwfs_pipeline_reset(fwfs_pipeline* p);

/* New controller parameters u_t = clip((1 - leak) u_{t-1} + gain c), from any thread,
 * taken at the next frame: gain finite and >= 0, leak in [0, 1], clip finite and >= 0
 * [rad] (0: no clipping). 0, or FWFS_ERROR_ARGUMENT (nothing changed; the message names
 * the first argument out of range). */
FWFS_RT_API int fwfs_pipeline_set_controller(fwfs_pipeline* p, double gain, double leak, double clip);

/* The controller parameters now in use (any of the pointers may be NULL). 0, or
 * FWFS_ERROR_ARGUMENT for a NULL pipeline. */
FWFS_RT_API int fwfs_pipeline_controller(const fwfs_pipeline* p, double* gain, double* leak, double* clip);

/* Loads and builds the calibration in `path` and hands it to the loop, which takes it at
 * the start of its next fwfs_pipeline_process() without waiting (from one thread other
 * than the loop's). The new calibration must keep the frame size and the actuator count;
 * the integrator's state, the controller parameters (fwfs_pipeline_set_controller) and
 * the telemetry ring are the pipeline's and stay (the file's GAIN, LEAK, CLIP, TELEMTRY
 * and TELFRAME are not used). A calibration offered earlier and not yet taken is replaced
 * and freed. 0 when offered; -1 on failure (NULL argument, a file that does not load,
 * another frame size or actuator count): the running calibration stays. */
FWFS_RT_API int fwfs_pipeline_reload(fwfs_pipeline* p, const char* path);

/* Frees the calibration the loop retired when it took a reloaded one (from the thread
 * that reloads): 1 when one was freed, 0 when none waited, -1 for a NULL pipeline. Until
 * it runs, the loop keeps its current calibration and leaves a newer offer waiting. */
FWFS_RT_API int fwfs_pipeline_collect(fwfs_pipeline* p);

/* 1 while a reloaded calibration waits for the loop to take it, 0 when none waits, -1
 * for a NULL pipeline. */
FWFS_RT_API int fwfs_pipeline_pending(const fwfs_pipeline* p);

/* Pops the oldest telemetry record into *record, its commands (actuators floats [rad])
 * into `commands` and its raw frame (frame_size floats) into `frame`; commands and frame
 * may be NULL. The frame is written only when the calibration records frames (TELFRAME
 * = T, see fwfs_pipeline_telemetry_frames()). Returns 1 when a record was read, 0 when
 * none waits, -1 for a NULL p or record. From one reader thread other than the loop's. */
FWFS_RT_API int fwfs_pipeline_telemetry_pop(fwfs_pipeline* p, fwfs_telemetry_record* record, float* commands,
                                            float* frame);

/* Capacity of the telemetry ring [records], and 1 when its records carry the raw frames
 * (0 when not); FWFS_ERROR_ARGUMENT for a NULL pipeline. */
FWFS_RT_API int fwfs_pipeline_telemetry_capacity(const fwfs_pipeline* p);
FWFS_RT_API int fwfs_pipeline_telemetry_frames(const fwfs_pipeline* p);

/* Records the telemetry ring dropped because it was full (nobody read them fast enough);
 * 0 for a NULL pipeline (with a message). */
FWFS_RT_API uint64_t fwfs_pipeline_telemetry_dropped(const fwfs_pipeline* p);

#ifdef __cplusplus
}
#endif

#endif /* FWFS_RT_H */
