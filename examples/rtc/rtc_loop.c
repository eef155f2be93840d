/* rtc_loop.c -- a real-time controller's reconstruction loop on shared memory, with the
 * fwfs_rt C API (fwfs_rt.h, CMake target fwfs_rt::c):
 *
 *   rtc_loop CALIBRATION.fits FRAMES_RING COMMANDS_RING [--frames K] [--cpu N] [--mlock]
 *            [--spin-us US]
 *
 * Loads the pipeline from the calibration file, attaches the frames ring (created by the
 * producer, N*N float32 values per slot), creates the commands ring (the same slot count,
 * one slot = the actuators' commands [rad], the frame's id and the pipeline's status in
 * the slot header; shm_ring.h has the layout), and for every new frame runs
 * fwfs_pipeline_process() and publishes the commands. It stops when the frames ring's
 * stop flag is set (once the frames published before are done), after K frames
 * (--frames), or on SIGINT/SIGTERM, then sets the commands ring's stop flag, removes the
 * commands ring's name and prints one line:
 *
 *   rtc_loop: frames=K missed=M ok=.. seed_only=.. non_finite_frame=.. no_flux=..
 *             saturated=.. non_finite_result=.. process_median_us=.. process_max_us=..
 *             e2e_median_us=.. e2e_max_us=..
 *
 * process_*: the wall time of fwfs_pipeline_process() [us]; e2e_*: from the frame's
 * publication (its slot's timestamp) to the commands' publication [us]; medians over the
 * last LATENCY_SAMPLES frames when there were more, maxima over all. missed: frames the
 * producer overwrote before the loop read them (the loop then takes the newest frame).
 *
 * Ring names are POSIX shared-memory names; "name" and "/name" are the same object,
 * /dev/shm/name on Linux.
 *
 * The loop: everything it touches is allocated, mapped and faulted in before it starts
 * (the frame and commands buffers, the latency samples, both rings); per frame it makes
 * no allocation, no system call other than clock_gettime (vDSO) and, while no frame has
 * come, nanosleep, and no output. Waiting: it spins on the frames ring's counter (with
 * the CPU's pause hint) for --spin-us microseconds after the last frame (default 200),
 * then checks it every SLEEP_NS (20 us) with nanosleep, so that an idle loop leaves its
 * core free; a frame that arrives during a sleep waits for its end (20 us plus the
 * kernel's timer slack, 50 us by default). Frames closer than the spin budget never wait
 * for a sleep: for a 1 kHz camera pass --spin-us 1000 or more, or -1 to spin for ever
 * (the lowest latency, one core busy: pin the loop with --cpu).
 * --cpu pins the loop's thread to one CPU (sched_setaffinity), --mlock locks every page
 * in memory (mlockall): each reports why it failed, if it does, and the loop carries on.
 */
#define _GNU_SOURCE /* sched_setaffinity, CPU_SET */
#include <errno.h>
#include <limits.h>
#include <sched.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <time.h>

#include <fwfs_rt.h>

#include "shm_ring.h"

#define LATENCY_SAMPLES (1u << 20) /* latency samples kept without --frames [frames] */
#define SLEEP_NS 20000L            /* check interval once the spin budget is spent [ns] */
#define STATUSES (FWFS_NON_FINITE_RESULT + 1)

static volatile sig_atomic_t g_signalled = 0;

static void on_signal(int sig) {
  (void)sig;
  g_signalled = 1;
}

static void cpu_relax(void) {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_ia32_pause();
#elif defined(__aarch64__)
  __asm__ __volatile__("yield");
#endif
}

static int usage(const char* argv0, const char* why) {
  fprintf(stderr,
          "%s: %s\nusage: %s CALIBRATION.fits FRAMES_RING COMMANDS_RING [--frames K] [--cpu N] [--mlock] "
          "[--spin-us US]\n",
          argv0, why, argv0);
  return 2;
}

/* A whole number in [lo, hi] from text, or 0 with *ok = 0. */
static long long parse_integer(const char* text, long long lo, long long hi, int* ok) {
  char* end = NULL;
  errno = 0;
  const long long v = strtoll(text, &end, 10);
  *ok = errno == 0 && end != text && *end == '\0' && v >= lo && v <= hi;
  return *ok ? v : 0;
}

static int compare_i64(const void* a, const void* b) {
  const int64_t x = *(const int64_t*)a, y = *(const int64_t*)b;
  return (x > y) - (x < y);
}

/* Median [us] of n samples [ns] (sorted in place). */
static double median_us(int64_t* v, size_t n) {
  if (n == 0) return 0;
  qsort(v, n, sizeof *v, compare_i64);
  return (n % 2 ? (double)v[n / 2] : 0.5 * ((double)v[n / 2 - 1] + (double)v[n / 2])) / 1e3;
}

/* Writes one byte of every page of [p, p + bytes) (zeros: the buffers start zeroed). */
static void touch_pages(void* p, size_t bytes) {
  volatile unsigned char* c = p;
  for (size_t i = 0; i < bytes; i += 4096) c[i] = 0;
}

/* Reads one byte of every page of [p, p + bytes). */
static void read_pages(const void* p, size_t bytes) {
  const volatile unsigned char* c = p;
  unsigned sum = 0;
  for (size_t i = 0; i < bytes; i += 4096) sum += c[i];
  (void)sum;
}

/* "/name" for "name" or "/name" (into buf). */
static const char* shm_name(const char* arg, char* buf, size_t len) {
  snprintf(buf, len, "%s%s", arg[0] == '/' ? "" : "/", arg);
  return buf;
}

int main(int argc, char** argv) {
  const char* argv0 = argv[0];
  const char* positional[3];
  int npos = 0, mlock_all = 0, cpu = -1;
  long long max_frames = 0, spin_us = 200;
  for (int i = 1; i < argc; ++i) {
    int ok = 1;
    if (strcmp(argv[i], "--mlock") == 0) {
      mlock_all = 1;
    } else if (strcmp(argv[i], "--frames") == 0 || strcmp(argv[i], "--cpu") == 0 ||
               strcmp(argv[i], "--spin-us") == 0) {
      if (i + 1 >= argc) return usage(argv0, "an option lacks its value");
      const char* opt = argv[i];
      const char* val = argv[++i];
      char why[160];
      if (strcmp(opt, "--frames") == 0) {
        max_frames = parse_integer(val, 1, LLONG_MAX, &ok);
        snprintf(why, sizeof why, "--frames: expected a whole number of frames >= 1, got '%s'", val);
      } else if (strcmp(opt, "--cpu") == 0) {
        cpu = (int)parse_integer(val, 0, CPU_SETSIZE - 1, &ok);
        snprintf(why, sizeof why, "--cpu: expected a CPU number in [0, %d], got '%s'", CPU_SETSIZE - 1, val);
      } else {
        spin_us = parse_integer(val, -1, 60000000, &ok);
        snprintf(why, sizeof why, "--spin-us: expected microseconds in [0, 6e7] or -1 (spin for ever), got '%s'",
                 val);
      }
      if (!ok) return usage(argv0, why);
    } else if (argv[i][0] == '-' && argv[i][1] == '-') {
      char why[160];
      snprintf(why, sizeof why, "unknown option '%s'", argv[i]);
      return usage(argv0, why);
    } else if (npos < 3) {
      positional[npos++] = argv[i];
    } else {
      return usage(argv0, "expected three arguments: the calibration file and two ring names");
    }
  }
  if (npos != 3) return usage(argv0, "expected three arguments: the calibration file and two ring names");
  char frames_name[256], commands_name[256], err[512];
  shm_name(positional[1], frames_name, sizeof frames_name);
  shm_name(positional[2], commands_name, sizeof commands_name);

  /* ---- off the loop: the pipeline, the rings, the buffers ---- */
  fwfs_pipeline* p = fwfs_pipeline_load(positional[0]);
  if (!p) {
    fprintf(stderr, "rtc_loop: %s\n", fwfs_last_error());
    return 1;
  }
  const int nn = fwfs_pipeline_frame_size(p), na = fwfs_pipeline_actuators(p);
  if (fwfs_pipeline_fft_may_allocate(p) == 1)
    fprintf(stderr, "rtc_loop: warning: an FFT plan of this calibration may allocate when it runs "
                    "(pick another grid N or FFT planner for an allocation-free loop)\n");
  shm_ring frames, commands;
  if (shm_ring_attach(&frames, frames_name, (uint32_t)nn, err, sizeof err) != 0) {
    fprintf(stderr, "rtc_loop: frames ring %s\n", err);
    fwfs_pipeline_free(p);
    return 1;
  }
  const size_t samples = max_frames > 0 ? (size_t)max_frames : LATENCY_SAMPLES;
  float* frame = calloc((size_t)nn, sizeof(float));
  float* out = calloc((size_t)na, sizeof(float));
  int64_t* process_ns = calloc(samples, sizeof(int64_t));
  int64_t* e2e_ns = calloc(samples, sizeof(int64_t));
  if (!frame || !out || !process_ns || !e2e_ns) {
    fprintf(stderr, "rtc_loop: out of memory for %zu latency samples\n", samples);
    free(frame);
    free(out);
    free(process_ns);
    free(e2e_ns);
    shm_ring_detach(&frames);
    fwfs_pipeline_free(p);
    return 1;
  }
  /* frames published from now on are the loop's: read the counter before the commands
   * ring exists, since its appearance tells the producer that the loop is ready */
  uint64_t next = shm_ring_published(&frames);
  if (shm_ring_create(&commands, commands_name, frames.slots, (uint32_t)na, err, sizeof err) != 0) {
    fprintf(stderr, "rtc_loop: commands ring %s\n", err);
    free(frame);
    free(out);
    free(process_ns);
    free(e2e_ns);
    shm_ring_detach(&frames);
    fwfs_pipeline_free(p);
    return 1;
  }

  struct sigaction sa;
  memset(&sa, 0, sizeof sa);
  sa.sa_handler = on_signal;
  sigemptyset(&sa.sa_mask);
  sigaction(SIGINT, &sa, NULL);
  sigaction(SIGTERM, &sa, NULL);

  if (cpu >= 0) {
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    if (sched_setaffinity(0, sizeof set, &set) != 0)
      fprintf(stderr, "rtc_loop: --cpu %d: sched_setaffinity failed: %s; the loop runs unpinned\n", cpu,
              strerror(errno));
  }
  if (mlock_all) {
    if (mlockall(MCL_CURRENT | MCL_FUTURE) != 0) {
      const int e = errno;
      struct rlimit lim;
      char limit[64] = "unknown";
      if (getrlimit(RLIMIT_MEMLOCK, &lim) == 0) {
        if (lim.rlim_cur == RLIM_INFINITY)
          snprintf(limit, sizeof limit, "unlimited");
        else
          snprintf(limit, sizeof limit, "%llu bytes", (unsigned long long)lim.rlim_cur);
      }
      fprintf(stderr,
              "rtc_loop: --mlock: mlockall failed: %s (RLIMIT_MEMLOCK %s; raise it with ulimit -l or grant "
              "CAP_IPC_LOCK); memory stays unlocked\n",
              strerror(e), limit);
    }
  }
  /* fault every page the loop touches in now (after mlockall, so they are locked too):
   * calloc may hand out pages the kernel maps on first use; the frames ring is read */
  touch_pages(frame, sizeof(float) * (size_t)nn);
  touch_pages(out, sizeof(float) * (size_t)na);
  touch_pages(process_ns, sizeof(int64_t) * samples);
  touch_pages(e2e_ns, sizeof(int64_t) * samples);
  read_pages(frames.base, frames.bytes);
  printf("rtc_loop: ready: frames of %d values from %s (%u slots), %d commands to %s\n", nn, frames_name,
         frames.slots, na, commands_name);
  fflush(stdout);

  /* ---- the loop ---- */
  uint64_t processed = 0, missed = 0, counts[STATUSES] = {0};
  int64_t process_max = 0, e2e_max = 0;
  const int64_t spin_ns = spin_us < 0 ? -1 : (int64_t)spin_us * 1000;
  const struct timespec nap = {0, SLEEP_NS};
  uint64_t idle_since = shm_ring_now_ns();
  while (!g_signalled) {
    const uint64_t published = shm_ring_published(&frames);
    if (published <= next) { /* no new frame */
      if (shm_ring_stopped(&frames)) break;
      if (spin_ns < 0 || (int64_t)(shm_ring_now_ns() - idle_since) < spin_ns)
        cpu_relax();
      else
        nanosleep(&nap, NULL);
      continue;
    }
    if (published - next > frames.slots) { /* overwritten already: take the newest */
      missed += published - 1 - next;
      next = published - 1;
    }
    uint64_t id = 0, stamp = 0;
    if (shm_ring_read(&frames, next, frame, &id, &stamp, NULL) != 0) {
      /* overwritten while it was read: retry with the newest frame */
      const uint64_t newest = shm_ring_published(&frames) - 1;
      missed += newest - next;
      next = newest;
      continue;
    }
    const uint64_t t0 = shm_ring_now_ns();
    const int status = fwfs_pipeline_process(p, frame, out);
    const uint64_t t1 = shm_ring_now_ns();
    shm_ring_write(&commands, out, id, status);
    const uint64_t t2 = shm_ring_now_ns();
    const int64_t dt = (int64_t)(t1 - t0), e2e = (int64_t)(t2 - stamp);
    process_ns[processed % samples] = dt;
    e2e_ns[processed % samples] = e2e;
    if (dt > process_max) process_max = dt;
    if (e2e > e2e_max) e2e_max = e2e;
    if (status >= 0 && status < STATUSES) ++counts[status];
    ++processed;
    ++next;
    idle_since = t2;
    if (max_frames > 0 && processed >= (uint64_t)max_frames) break;
  }

  /* ---- after the loop ---- */
  shm_ring_set_stop(&commands);
  const size_t kept = processed < samples ? (size_t)processed : samples;
  const double process_median = median_us(process_ns, kept), e2e_median = median_us(e2e_ns, kept);
  printf("rtc_loop: frames=%llu missed=%llu", (unsigned long long)processed, (unsigned long long)missed);
  for (int s = 0; s < STATUSES; ++s) printf(" %s=%llu", fwfs_status_name(s), (unsigned long long)counts[s]);
  printf(" process_median_us=%.1f process_max_us=%.1f e2e_median_us=%.1f e2e_max_us=%.1f\n", process_median,
         (double)process_max / 1e3, e2e_median, (double)e2e_max / 1e3);
  fflush(stdout);
  shm_unlink(commands_name);
  shm_ring_detach(&commands);
  shm_ring_detach(&frames);
  free(frame);
  free(out);
  free(process_ns);
  free(e2e_ns);
  fwfs_pipeline_free(p);
  return 0;
}
