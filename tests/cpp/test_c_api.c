/* test_c_api.c -- the C API (fwfs_rt.h, library fwfs_rt::c) from a C99 program, built
 * against the installed package and driven by tests/test_cpp.py, which writes into DIR:
 *
 *   cal_a.fits      the calibration loaded first (telemetry of CAP records with frames)
 *   cal_b.fits      the same sizes, another calibration (reloaded after KA frames)
 *   cal_other.fits  one actuator fewer (a reload the pipeline must refuse)
 *   cal_rows.fits   a row-global PCuReD seed (format version 3), no NOPE iteration
 *   rows.f32        the commands Python's pipeline on cal_rows computed for the first
 *                   3 frames (float32)
 *   frames.f32      KA + KB + 1 raw frames, N*N float32 each, native byte order
 *   expected.f32    the commands Python's fwfs_rt.Pipeline computed for them (float32)
 *   meta.txt        "N NA KA KB CAP GAIN_A GAIN_B ITER_A ITER_B" (ITER: NOPE iterations
 *                   per frame of cal_a, cal_b) then the KA + KB + 1 expected statuses
 *
 * The sequence: KA frames on cal_a; reload of cal_b and set_controller(GAIN_B, 0, 0); KB
 * frames; reset; one more frame. Python ran the same sequence (reconfigure and
 * set_controller take effect at the next frame in both). Every check prints a FAIL line
 * when it fails; the last line is "test_c_api: C checks, F failed"; the exit status is 1
 * when any failed.
 *
 * Tolerance of the commands. The C library and Python's extension are two builds of the
 * same float32 code; their results differ only where the compilers or FFTW order the
 * operations differently (vector width, fused multiply-adds, the FFT codelets FFTW's
 * planner picks). One float32 rounding is at most 2^-24 = 6e-8 relative; the chain adds
 * sums of up to N*N terms (the MVM rows), N-point FFTs, three NOPE iterations, a sparse
 * LDL^T solve and the integrator's sum over frames, so a reordering moves a command by a
 * few hundred roundings of the largest terms at worst, ~1e-6 of the largest command in
 * practice. 1e-5 of the frame's largest command bounds that with a margin, while any real
 * defect (a stage skipped, a wrong sign, an axis swapped, a stale calibration, a wrong
 * gain) moves the commands by a large fraction of their size. A refused frame must hold
 * the previous commands exactly (bit for bit).
 */
#define _POSIX_C_SOURCE 200809L /* pthreads */
#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <fwfs_rt.h>

#define REL_TOLERANCE 1e-5

static int checks = 0, failures = 0;

static int check(int ok, const char* what, const char* detail) {
  ++checks;
  if (!ok) {
    ++failures;
    printf("FAIL: %s%s%s\n", what, detail ? ": " : "", detail ? detail : "");
  }
  return ok;
}

/* The call failed with a message naming `function` and containing `needle`. */
static void check_message(const char* what, const char* function, const char* needle) {
  const char* m = fwfs_last_error();
  char detail[1024];
  snprintf(detail, sizeof detail, "message \"%s\" should name %s and contain \"%s\"", m ? m : "(null)", function,
           needle);
  check(m && strstr(m, function) && strstr(m, needle), what, detail);
}

static char* path_in(const char* dir, const char* name) {
  size_t n = strlen(dir) + strlen(name) + 2;
  char* p = malloc(n);
  if (!p) {
    fprintf(stderr, "out of memory\n");
    exit(2);
  }
  snprintf(p, n, "%s/%s", dir, name);
  return p;
}

/* The whole file; *size its length [bytes]. Exits when it cannot be read (a set-up error). */
static unsigned char* read_file(const char* path, size_t* size) {
  FILE* f = fopen(path, "rb");
  if (!f) {
    fprintf(stderr, "%s: %s\n", path, strerror(errno));
    exit(2);
  }
  fseek(f, 0, SEEK_END);
  long n = ftell(f);
  fseek(f, 0, SEEK_SET);
  unsigned char* data = malloc(n > 0 ? (size_t)n : 1);
  if (!data || (n > 0 && fread(data, 1, (size_t)n, f) != (size_t)n)) {
    fprintf(stderr, "%s: cannot read %ld bytes\n", path, n);
    exit(2);
  }
  fclose(f);
  *size = (size_t)n;
  return data;
}

static void write_file(const char* path, const unsigned char* data, size_t size) {
  FILE* f = fopen(path, "wb");
  if (!f || fwrite(data, 1, size, f) != size || fclose(f) != 0) {
    fprintf(stderr, "%s: cannot write\n", path);
    exit(2);
  }
}

/* ---- the message is per thread ---- */
static void* fresh_thread(void* arg) {
  const char* m = fwfs_last_error();
  *(int*)arg = (m != NULL && m[0] == '\0');
  return NULL;
}

/* ---- comparison of one frame's commands ---- */
static double worst_relative = 0;

static void compare_commands(const char* phase, int t, const float* got, const float* want, const float* held,
                             int na, int status) {
  char detail[256];
  if (status >= FWFS_NON_FINITE_FRAME && held) {
    snprintf(detail, sizeof detail, "%s frame %d: a refused frame must return the previous commands", phase, t);
    check(memcmp(got, held, sizeof(float) * (size_t)na) == 0, "held commands", detail);
  }
  double largest = 0, diff = 0;
  int where = 0;
  for (int a = 0; a < na; ++a) {
    if (fabs(want[a]) > largest) largest = fabs(want[a]);
    const double d = fabs((double)got[a] - (double)want[a]);
    if (!(d <= diff)) diff = d, where = a; /* NaN counts as the worst */
  }
  const double rel = largest > 0 ? diff / largest : diff;
  if (!(rel <= worst_relative)) worst_relative = rel;
  snprintf(detail, sizeof detail, "%s frame %d: actuator %d is %.9g, expected %.9g (|error| %.3g > %.0e x %.6g)",
           phase, t, where, got[where], want[where], diff, REL_TOLERANCE, largest);
  check(diff <= REL_TOLERANCE * largest, "commands", detail);
}

/* Pops `count` records and checks them against what the loop returned; frames first..
 * first+count-1 of `frames`, whose commands and statuses the loop recorded. */
static void check_telemetry(fwfs_pipeline* p, int count, int first, const float* frames, const float* returned,
                            const int* statuses, int nn, int na, int iterations, float* commands, float* frame) {
  char detail[256];
  for (int k = 0; k < count; ++k) {
    fwfs_telemetry_record r;
    memset(&r, 0xff, sizeof r);
    const int t = first + k;
    snprintf(detail, sizeof detail, "record %d", t);
    if (!check(fwfs_pipeline_telemetry_pop(p, &r, commands, frame) == 1, "telemetry_pop returns 1", detail)) return;
    snprintf(detail, sizeof detail, "record %d: frame counter %llu, status %d", t, (unsigned long long)r.frame,
             (int)r.status);
    check(r.frame == (uint64_t)t && r.status == statuses[t], "telemetry counter and status", detail);
    int64_t parts = 0;
    int ok = r.ns[FWFS_STAGE_TOTAL] > 0;
    for (int s = 0; s < FWFS_STAGE_TOTAL; ++s) {
      ok = ok && r.ns[s] >= 0;
      parts += r.ns[s];
    }
    snprintf(detail, sizeof detail, "record %d: total %lld ns, stages %lld ns", t, (long long)r.ns[FWFS_STAGE_TOTAL],
             (long long)parts);
    check(ok && parts <= r.ns[FWFS_STAGE_TOTAL], "telemetry stage times", detail);
    snprintf(detail, sizeof detail, "record %d: %d NOPE updates, residual norms %g, %g (at most %d updates)", t,
             (int)r.nope_iterations, r.residual_first, r.residual_last, iterations);
    if (r.status >= FWFS_NON_FINITE_FRAME)
      check(r.nope_iterations == 0, "telemetry: no NOPE on a refused frame", detail);
    else
      check(r.nope_iterations >= 0 && r.nope_iterations <= iterations && isfinite(r.residual_first) &&
                isfinite(r.residual_last) && r.residual_first > 0 && r.residual_last >= 0,
            "telemetry NOPE figures (from the calibration in use)", detail);
    snprintf(detail, sizeof detail, "record %d", t);
    check(memcmp(commands, returned + (size_t)t * na, sizeof(float) * (size_t)na) == 0,
          "telemetry commands are those returned", detail);
    check(memcmp(frame, frames + (size_t)t * nn, sizeof(float) * (size_t)nn) == 0,
          "telemetry frame is the frame processed", detail);
  }
}

int main(int argc, char** argv) {
  if (argc != 2) {
    fprintf(stderr, "usage: %s DIR (see the comment at the top of test_c_api.c)\n", argv[0]);
    return 2;
  }
  const char* dir = argv[1];
  char* cal_a = path_in(dir, "cal_a.fits");
  char* cal_b = path_in(dir, "cal_b.fits");
  char* cal_other = path_in(dir, "cal_other.fits");
  char* missing = path_in(dir, "missing.fits");
  char* truncated = path_in(dir, "truncated.fits");
  char* meta_path = path_in(dir, "meta.txt");
  char* frames_path = path_in(dir, "frames.f32");
  char* expected_path = path_in(dir, "expected.f32");

  /* ---- the inputs ---- */
  int N, NA, KA, KB, CAP, ITER_A, ITER_B;
  double gain_a, gain_b;
  FILE* meta = fopen(meta_path, "r");
  if (!meta ||
      fscanf(meta, "%d %d %d %d %d %lf %lf %d %d", &N, &NA, &KA, &KB, &CAP, &gain_a, &gain_b, &ITER_A, &ITER_B) !=
          9 ||
      N < 2 || NA < 1 || KA < 1 || KB < 1 || CAP < 1 || KA > CAP || KB <= CAP || ITER_A < 1 || ITER_B < 1) {
    fprintf(stderr, "%s: expected \"N NA KA KB CAP GAIN_A GAIN_B ITER_A ITER_B\" with KA <= CAP < KB\n",
            meta_path);
    return 2;
  }
  const int F = KA + KB + 1, nn = N * N;
  int* statuses = malloc(sizeof(int) * (size_t)F);
  for (int t = 0; t < F; ++t)
    if (fscanf(meta, "%d", &statuses[t]) != 1) {
      fprintf(stderr, "%s: expected %d statuses\n", meta_path, F);
      return 2;
    }
  fclose(meta);
  size_t frames_bytes, expected_bytes;
  float* frames = (float*)read_file(frames_path, &frames_bytes);
  float* expected = (float*)read_file(expected_path, &expected_bytes);
  if (frames_bytes != sizeof(float) * (size_t)F * nn || expected_bytes != sizeof(float) * (size_t)F * NA) {
    fprintf(stderr, "frames.f32, expected.f32: expected %d frames of %d and %d float32 values\n", F, nn, NA);
    return 2;
  }
  float* returned = calloc((size_t)F * NA, sizeof(float));
  float* commands = calloc((size_t)NA, sizeof(float));
  float* frame = calloc((size_t)nn, sizeof(float));
  int* got_status = calloc((size_t)F, sizeof(int));

  printf("version %s\n", fwfs_version());
  check(strlen(fwfs_version()) >= 5, "fwfs_version", fwfs_version());

  /* ---- status names (tests/test_cpp.py compares 0..5 with fwfs_rt.STATUSES) ---- */
  for (int s = -1; s <= FWFS_LOCK_RESET + 1; ++s) printf("status %d %s\n", s, fwfs_status_name(s));
  check(strcmp(fwfs_status_name(FWFS_OK), "ok") == 0, "status name of FWFS_OK", fwfs_status_name(FWFS_OK));
  check(strcmp(fwfs_status_name(FWFS_NON_FINITE_FRAME), "non_finite_frame") == 0, "status name of 2",
        fwfs_status_name(2));
  check(strcmp(fwfs_status_name(FWFS_ERROR_ARGUMENT), "error_argument") == 0, "status name of -1",
        fwfs_status_name(-1));
  check(strcmp(fwfs_status_name(FWFS_LOCK_RESET), "lock_reset") == 0, "status name of 6", fwfs_status_name(6));
  check(strcmp(fwfs_status_name(7), "unknown") == 0 && strcmp(fwfs_status_name(-2), "unknown") == 0 &&
            strcmp(fwfs_status_name(1 << 30), "unknown") == 0,
        "status names out of range", NULL);

  /* ---- no message before a failure, and one per thread ---- */
  check(fwfs_last_error() != NULL && fwfs_last_error()[0] == '\0', "no message before any failure",
        fwfs_last_error());

  /* ---- NULL arguments ---- */
  check(fwfs_pipeline_load(NULL) == NULL, "load(NULL) returns NULL", NULL);
  check_message("load(NULL)", "fwfs_pipeline_load", "path");
  {
    int fresh = 0;
    pthread_t th;
    if (check(pthread_create(&th, NULL, fresh_thread, &fresh) == 0, "pthread_create", NULL)) {
      pthread_join(th, NULL);
      check(fresh, "another thread has no message (the message is per thread)", NULL);
    }
    check_message("the failing thread keeps its message", "fwfs_pipeline_load", "path");
  }
  check(fwfs_pipeline_frame_size(NULL) == FWFS_ERROR_ARGUMENT, "frame_size(NULL)", NULL);
  check_message("frame_size(NULL)", "fwfs_pipeline_frame_size", "pipeline");
  check(fwfs_pipeline_actuators(NULL) == FWFS_ERROR_ARGUMENT, "actuators(NULL)", NULL);
  check_message("actuators(NULL)", "fwfs_pipeline_actuators", "pipeline");
  check(fwfs_pipeline_fft_may_allocate(NULL) == FWFS_ERROR_ARGUMENT, "fft_may_allocate(NULL)", NULL);
  check_message("fft_may_allocate(NULL)", "fwfs_pipeline_fft_may_allocate", "pipeline");
  check(fwfs_pipeline_process(NULL, frame, commands) == FWFS_ERROR_ARGUMENT, "process(NULL, ...)", NULL);
  check_message("process(NULL, ...)", "fwfs_pipeline_process", "pipeline");
  check(fwfs_pipeline_reset(NULL) == FWFS_ERROR_ARGUMENT, "reset(NULL)", NULL);
  check_message("reset(NULL)", "fwfs_pipeline_reset", "pipeline");
  check(fwfs_pipeline_set_controller(NULL, 0.3, 0, 0) == FWFS_ERROR_ARGUMENT, "set_controller(NULL, ...)", NULL);
  check_message("set_controller(NULL, ...)", "fwfs_pipeline_set_controller", "pipeline");
  check(fwfs_pipeline_controller(NULL, NULL, NULL, NULL) == FWFS_ERROR_ARGUMENT, "controller(NULL, ...)", NULL);
  check_message("controller(NULL, ...)", "fwfs_pipeline_controller", "pipeline");
  check(fwfs_pipeline_reload(NULL, cal_b) == FWFS_ERROR_ARGUMENT, "reload(NULL, path)", NULL);
  check_message("reload(NULL, path)", "fwfs_pipeline_reload", "pipeline");
  check(fwfs_pipeline_collect(NULL) == -1, "collect(NULL)", NULL);
  check_message("collect(NULL)", "fwfs_pipeline_collect", "pipeline");
  check(fwfs_pipeline_pending(NULL) == -1, "pending(NULL)", NULL);
  check_message("pending(NULL)", "fwfs_pipeline_pending", "pipeline");
  {
    fwfs_telemetry_record r;
    check(fwfs_pipeline_telemetry_pop(NULL, &r, NULL, NULL) == -1, "telemetry_pop(NULL, ...)", NULL);
    check_message("telemetry_pop(NULL, ...)", "fwfs_pipeline_telemetry_pop", "pipeline");
  }
  check(fwfs_pipeline_telemetry_capacity(NULL) == FWFS_ERROR_ARGUMENT, "telemetry_capacity(NULL)", NULL);
  check_message("telemetry_capacity(NULL)", "fwfs_pipeline_telemetry_capacity", "pipeline");
  check(fwfs_pipeline_telemetry_frames(NULL) == FWFS_ERROR_ARGUMENT, "telemetry_frames(NULL)", NULL);
  check_message("telemetry_frames(NULL)", "fwfs_pipeline_telemetry_frames", "pipeline");
  check(fwfs_pipeline_telemetry_dropped(NULL) == 0, "telemetry_dropped(NULL)", NULL);
  check_message("telemetry_dropped(NULL)", "fwfs_pipeline_telemetry_dropped", "pipeline");
  fwfs_pipeline_free(NULL); /* allowed */

  /* ---- files that do not load ---- */
  check(fwfs_pipeline_load(missing) == NULL, "load(missing file) returns NULL", missing);
  check_message("load(missing file)", "fwfs_pipeline_load", missing);
  {
    size_t size;
    unsigned char* whole = read_file(cal_a, &size);
    write_file(truncated, whole, size / 2);
    free(whole);
  }
  check(fwfs_pipeline_load(truncated) == NULL, "load(truncated file) returns NULL", truncated);
  check_message("load(truncated file)", "fwfs_pipeline_load", truncated);

  /* ---- the pipeline ---- */
  fwfs_pipeline* p = fwfs_pipeline_load(cal_a);
  if (!check(p != NULL, "load(cal_a.fits)", fwfs_last_error())) {
    printf("test_c_api: %d checks, %d failed\n", checks, failures);
    return 1;
  }
  {
    char detail[128];
    snprintf(detail, sizeof detail, "%d and %d, expected %d and %d", fwfs_pipeline_frame_size(p),
             fwfs_pipeline_actuators(p), nn, NA);
    check(fwfs_pipeline_frame_size(p) == nn && fwfs_pipeline_actuators(p) == NA, "frame_size and actuators", detail);
    snprintf(detail, sizeof detail, "capacity %d, frames %d, expected %d and 1", fwfs_pipeline_telemetry_capacity(p),
             fwfs_pipeline_telemetry_frames(p), CAP);
    check(fwfs_pipeline_telemetry_capacity(p) == CAP && fwfs_pipeline_telemetry_frames(p) == 1, "telemetry sizes",
          detail);
    const int may = fwfs_pipeline_fft_may_allocate(p);
    printf("fft_may_allocate %d\n", may);
    check(may == 0 || may == 1, "fft_may_allocate is 0 or 1", NULL);
    double g = -1, l = -1, c = -1;
    check(fwfs_pipeline_controller(p, &g, &l, &c) == 0 && g == gain_a && l == 0 && c == 0,
          "controller from the calibration", NULL);
    check(fwfs_pipeline_pending(p) == 0 && fwfs_pipeline_collect(p) == 0, "nothing pending or retired", NULL);
  }
  /* a success leaves the last failure's message alone */
  check_message("message kept across successful calls", "fwfs_pipeline_load", truncated);

  /* NULL frame or commands: nothing done */
  check(fwfs_pipeline_process(p, NULL, commands) == FWFS_ERROR_ARGUMENT, "process(p, NULL, commands)", NULL);
  check_message("process(p, NULL, commands)", "fwfs_pipeline_process", "frame");
  check(fwfs_pipeline_process(p, frames, NULL) == FWFS_ERROR_ARGUMENT, "process(p, frame, NULL)", NULL);
  check_message("process(p, frame, NULL)", "fwfs_pipeline_process", "commands");
  check(fwfs_pipeline_reload(p, NULL) == FWFS_ERROR_ARGUMENT, "reload(p, NULL)", NULL);
  check_message("reload(p, NULL)", "fwfs_pipeline_reload", "path");
  {
    fwfs_telemetry_record r;
    check(fwfs_pipeline_telemetry_pop(p, NULL, commands, NULL) == -1, "telemetry_pop(p, NULL, ...)", NULL);
    check_message("telemetry_pop(p, NULL, ...)", "fwfs_pipeline_telemetry_pop", "record");
    check(fwfs_pipeline_telemetry_pop(p, &r, commands, frame) == 0, "no telemetry before a frame", NULL);
  }

  /* ---- KA frames on cal_a ---- */
  for (int t = 0; t < KA; ++t) {
    float* out = returned + (size_t)t * NA;
    got_status[t] = fwfs_pipeline_process(p, frames + (size_t)t * nn, out);
    char detail[128];
    snprintf(detail, sizeof detail, "frame %d: %s, expected %s", t, fwfs_status_name(got_status[t]),
             fwfs_status_name(statuses[t]));
    check(got_status[t] == statuses[t], "status", detail);
    compare_commands("cal_a", t, out, expected + (size_t)t * NA, t > 0 ? out - NA : NULL, NA, got_status[t]);
  }
  check_telemetry(p, KA, 0, frames, returned, got_status, nn, NA, ITER_A, commands, frame);
  {
    fwfs_telemetry_record r;
    check(fwfs_pipeline_telemetry_pop(p, &r, NULL, NULL) == 0, "telemetry drained", NULL);
    check(fwfs_pipeline_telemetry_dropped(p) == 0, "no telemetry dropped", NULL);
  }

  /* ---- the controller's range ---- */
  {
    const double inf = HUGE_VAL, not_a_number = nan("");
    const struct {
      double g, l, c;
      const char* name;
    } bad[] = {{-1, 0, 0, "gain"},  {not_a_number, 0, 0, "gain"},   {inf, 0, 0, "gain"}, {0.3, -0.1, 0, "leak"},
               {0.3, 1.5, 0, "leak"}, {0.3, not_a_number, 0, "leak"}, {0.3, 0, -1, "clip"}, {0.3, 0, inf, "clip"},
               {0.3, 0, not_a_number, "clip"}};
    for (size_t k = 0; k < sizeof bad / sizeof bad[0]; ++k) {
      char what[96];
      snprintf(what, sizeof what, "set_controller(%g, %g, %g)", bad[k].g, bad[k].l, bad[k].c);
      check(fwfs_pipeline_set_controller(p, bad[k].g, bad[k].l, bad[k].c) == FWFS_ERROR_ARGUMENT, what,
            "expected FWFS_ERROR_ARGUMENT");
      check_message(what, "fwfs_pipeline_set_controller", bad[k].name);
      check_message(what, "fwfs_pipeline_set_controller", "expected");
    }
    double g = -1, l = -1, c = -1;
    check(fwfs_pipeline_controller(p, &g, &l, &c) == 0 && g == gain_a && l == 0 && c == 0,
          "refused controller values change nothing", NULL);
  }

  /* ---- reloads that must be refused: the running calibration stays ---- */
  check(fwfs_pipeline_reload(p, cal_other) == -1, "reload(another actuator count) returns -1", NULL);
  check_message("reload(another actuator count)", "fwfs_pipeline_reload", cal_other);
  check_message("reload(another actuator count)", "fwfs_pipeline_reload", "actuators");
  check(fwfs_pipeline_reload(p, missing) == -1, "reload(missing file) returns -1", NULL);
  check_message("reload(missing file)", "fwfs_pipeline_reload", missing);
  check(fwfs_pipeline_reload(p, truncated) == -1, "reload(truncated file) returns -1", NULL);
  check_message("reload(truncated file)", "fwfs_pipeline_reload", truncated);
  check(fwfs_pipeline_pending(p) == 0, "a refused reload leaves nothing pending", NULL);

  /* ---- reload of cal_b and a new gain, taken at the next frame ---- */
  check(fwfs_pipeline_reload(p, cal_b) == 0, "reload(cal_b.fits) returns 0", fwfs_last_error());
  check(fwfs_pipeline_pending(p) == 1, "cal_b is pending until the next frame", NULL);
  check(fwfs_pipeline_collect(p) == 0, "nothing retired before the next frame", NULL);
  check(fwfs_pipeline_set_controller(p, gain_b, 0, 0) == 0, "set_controller(GAIN_B, 0, 0)", fwfs_last_error());
  for (int t = KA; t < KA + KB; ++t) {
    float* out = returned + (size_t)t * NA;
    got_status[t] = fwfs_pipeline_process(p, frames + (size_t)t * nn, out);
    if (t == KA) {
      check(fwfs_pipeline_pending(p) == 0, "the loop took cal_b", NULL);
      check(fwfs_pipeline_collect(p) == 1, "collect frees the retired calibration", NULL);
      check(fwfs_pipeline_collect(p) == 0, "collect frees it once", NULL);
    }
    char detail[128];
    snprintf(detail, sizeof detail, "frame %d: %s, expected %s", t, fwfs_status_name(got_status[t]),
             fwfs_status_name(statuses[t]));
    check(got_status[t] == statuses[t], "status", detail);
    compare_commands("cal_b", t, out, expected + (size_t)t * NA, out - NA, NA, got_status[t]);
  }
  /* KB > CAP frames without a reader: the ring kept the first CAP and dropped the rest */
  check_telemetry(p, CAP, KA, frames, returned, got_status, nn, NA, ITER_B, commands, frame);
  {
    fwfs_telemetry_record r;
    char detail[96];
    snprintf(detail, sizeof detail, "%llu, expected %d", (unsigned long long)fwfs_pipeline_telemetry_dropped(p),
             KB - CAP);
    check(fwfs_pipeline_telemetry_pop(p, &r, NULL, NULL) == 0, "telemetry drained after a full ring", NULL);
    check(fwfs_pipeline_telemetry_dropped(p) == (uint64_t)(KB - CAP), "telemetry dropped when full", detail);
  }

  /* ---- reset: the integrator starts afresh ---- */
  {
    const int t = KA + KB;
    check(fwfs_pipeline_reset(p) == 0, "reset", NULL);
    float* out = returned + (size_t)t * NA;
    got_status[t] = fwfs_pipeline_process(p, frames + (size_t)t * nn, out);
    check(got_status[t] == statuses[t], "status after reset", fwfs_status_name(got_status[t]));
    compare_commands("after reset", t, out, expected + (size_t)t * NA, NULL, NA, got_status[t]);
  }

  /* a reload offered and never taken is freed with the pipeline (the sanitizer run checks
   * that nothing leaks) */
  check(fwfs_pipeline_reload(p, cal_b) == 0 && fwfs_pipeline_pending(p) == 1, "reload left pending at free", NULL);
  fwfs_pipeline_free(p);

  /* ---- one frame split over 2 threads: cal_a's first frames, the same commands (other
   * FFT plans: within the same rounding tolerance as the 1-thread pipeline's) ---- */
  check(fwfs_pipeline_load_threads(cal_a, 0, NULL, 0) == NULL, "load_threads(threads = 0) returns NULL", NULL);
  check_message("load_threads(threads = 0)", "fwfs_pipeline_load", "threads");
  {
    const int cpu = 0;
    check(fwfs_pipeline_load_threads(cal_a, 3, &cpu, 1) == NULL, "load_threads(3 threads, 1 pin) returns NULL", NULL);
    check_message("load_threads(3 threads, 1 pin)", "fwfs_pipeline_load", "pin");
  }
  fwfs_pipeline* p2 = fwfs_pipeline_load_threads(cal_a, 2, NULL, 0);
  if (check(p2 != NULL, "load_threads(cal_a.fits, 2 threads)", fwfs_last_error())) {
    for (int t = 0; t < KA; ++t) {
      float* out = returned + (size_t)t * NA;
      const int s = fwfs_pipeline_process(p2, frames + (size_t)t * nn, out);
      check(s == statuses[t], "status, 2 threads", fwfs_status_name(s));
      compare_commands("cal_a, 2 threads", t, out, expected + (size_t)t * NA, t > 0 ? out - NA : NULL, NA, s);
    }
    check(fwfs_pipeline_reload(p2, cal_b) == 0, "reload(cal_b.fits), 2 threads", fwfs_last_error());
    {
      const int s = fwfs_pipeline_process(p2, frames + (size_t)KA * nn, returned);
      check(s >= FWFS_OK && fwfs_pipeline_pending(p2) == 0 && fwfs_pipeline_collect(p2) == 1,
            "the 2-thread loop took cal_b", fwfs_status_name(s));
    }
    fwfs_pipeline_free(p2);
  }

  /* ---- a row-global PCuReD seed: its packed operators from the file ---- */
  {
    char* cal_rows = path_in(dir, "cal_rows.fits");
    char* rows_path = path_in(dir, "rows.f32");
    size_t rows_bytes;
    float* rows_expected = (float*)read_file(rows_path, &rows_bytes);
    fwfs_pipeline* q = fwfs_pipeline_load(cal_rows);
    check(q != NULL, "load of a row-global calibration", fwfs_last_error());
    check(rows_bytes == sizeof(float) * 3 * (size_t)NA, "rows.f32 holds 3 frames of commands", rows_path);
    if (q && rows_bytes == sizeof(float) * 3 * (size_t)NA)
      for (int t = 0; t < 3; ++t) {
        const int st = fwfs_pipeline_process(q, frames + (size_t)t * nn, commands);
        check(st == statuses[t], "row-global seed: status", fwfs_status_name(st));
        compare_commands("row-global seed", t, commands, rows_expected + (size_t)t * NA, NULL, NA, st);
      }
    fwfs_pipeline_free(q);
    free(rows_expected);
    free(rows_path);
    free(cal_rows);
  }

  printf("frames %d statuses", F);
  for (int t = 0; t < F; ++t) printf(" %d", got_status[t]);
  printf("\nworst relative error %.3e (tolerance %.0e)\n", worst_relative, REL_TOLERANCE);
  printf("test_c_api: %d checks, %d failed\n", checks, failures);
  free(statuses);
  free(frames);
  free(expected);
  free(returned);
  free(commands);
  free(frame);
  free(got_status);
  free(cal_a);
  free(cal_b);
  free(cal_other);
  free(missing);
  free(truncated);
  free(meta_path);
  free(frames_path);
  free(expected_path);
  return failures ? 1 : 0;
}
