// fwfs/pool.hpp -- a pool of spinning worker threads that split one frame's work.
//
// A Pool of `threads` shares runs a job over [0, n): share 0 on the calling thread,
// shares 1 .. threads-1 on worker threads made once, at construction (never on the
// real-time path), each optionally pinned to a CPU. A job is a plain function pointer
// and a context pointer (no std::function, nothing allocated, nothing thrown on
// dispatch). run() returns when every share is done: it is a barrier.
//
// The split is fixed by (n, grain, threads) alone: the items are cut into blocks of
// `grain` (the last one shorter), and share s takes blocks [B s / S, B (s + 1) / S). A
// computation that keeps one partial result per block and adds them in block order
// therefore gives the same bits with any number of threads (detail::parallel_blocked_sum).
//
// Waiting. FFTW's own threads lose at the sizes of a frame (N = 160: ~70 us per
// transform) because a sleeping thread takes tens of microseconds to wake up; here a
// worker waits for the next job by spinning on an atomic epoch with the CPU's pause
// instruction, so it starts a job within about a hundred nanoseconds. An idle pipeline
// must not burn a core forever, so the wait is bounded in three steps, by the time since
// the worker's last job: spinning with pause up to kSpinNs (2 ms: a loop at 500 Hz and
// above never leaves it), then std::this_thread::yield() between spins up to kYieldNs
// (50 ms: the core goes to whoever wants it), then sleeps of kSleepNs (200 us) between
// checks. The first frame after a pause of more than 50 ms may therefore start up to
// ~0.3 ms late on the workers' shares; no condition variable or futex is used (the
// caller never makes a system call to dispatch). The calling thread, after its own
// share, waits for the workers by spinning with pause; after kLateSpins pauses (~0.1 ms:
// a worker that late has lost its core to another process) it yields between looks.
// On an oversubscribed machine (more runnable threads than cores) a split frame is
// therefore slower than one thread: every pass ends on a barrier that waits for a
// descheduled thread. The pool is for cores the loop owns (pinned, otherwise idle).
//
// Threads: run() belongs to one thread at a time (the loop's). set_serial() may be called
// from any thread; it takes effect at the next run(). A Pool is not copyable or movable.
#pragma once

#include <atomic>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#if defined(__linux__)
#include <pthread.h>
#include <sched.h>
#endif
#if defined(__x86_64__) || defined(__i386__) || defined(_M_X64)
#include <immintrin.h>
#endif

namespace fwfs {

#if defined(FWFS_POOL_TRACE)
/// Profiling only (bench/nope_split.cpp defines FWFS_POOL_TRACE): after every split
/// run(), the pool calls this hook with each share's start and end (steady_clock ns) and
/// the time the caller published the job. Never compiled into the library.
using PoolTraceHook = void (*)(int shares, std::int64_t published, const std::int64_t* start, const std::int64_t* end);
inline PoolTraceHook& pool_trace_hook() {
  static PoolTraceHook h = nullptr;
  return h;
}
inline std::int64_t pool_trace_now() noexcept {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now().time_since_epoch())
      .count();
}
#endif

#if defined(CPU_SETSIZE)
constexpr int kPoolCpus = CPU_SETSIZE;  ///< CPU numbers a pin may name: [0, kPoolCpus)
#else
constexpr int kPoolCpus = 1024;
#endif

/// The most threads of a pool (a frame is split over a few cores, not a node).
constexpr int kMaxPoolThreads = 64;

/// A pool job: items [begin, end) of the job, as share `share` of the pool.
using PoolJob = void (*)(void* context, std::size_t begin, std::size_t end, int share);

namespace detail {
/// The CPU's spin-wait hint (pause on x86, yield on ARM): a spinning loop then neither
/// floods the memory pipeline nor starves the core's other hardware thread.
inline void cpu_relax() noexcept {
#if defined(__x86_64__) || defined(__i386__) || defined(_M_X64)
  _mm_pause();
#elif defined(__aarch64__) || defined(__arm__)
  asm volatile("yield" ::: "memory");
#else
  std::atomic_signal_fence(std::memory_order_seq_cst);
#endif
}
}  // namespace detail

class Pool {
 public:
  static constexpr std::int64_t kSpinNs = 2'000'000;   ///< spin with pause this long after a job [ns]
  static constexpr std::int64_t kYieldNs = 50'000'000; ///< then yield between spins up to this [ns]
  static constexpr std::int64_t kSleepNs = 200'000;    ///< then sleep this long between checks [ns]
  static constexpr int kLateSpins = 4096;             ///< the caller's pauses waiting for the workers before it yields

  /// threads: shares of a job (>= 1; threads - 1 workers are started). pin: empty, or
  /// threads - 1 CPU numbers, worker k (share k + 1) pinned to pin[k] (Linux; the
  /// calling thread, share 0, is the caller's to pin). Throws std::invalid_argument
  /// naming the argument when a value is out of range or a worker cannot be pinned.
  explicit Pool(int threads = 1, const std::vector<int>& pin = {}) : shares_(threads) {
    if (threads < 1 || threads > kMaxPoolThreads)
      throw std::invalid_argument("threads: must be in [1, " + std::to_string(kMaxPoolThreads) + "], got " +
                                  std::to_string(threads));
    if (!pin.empty() && pin.size() != static_cast<std::size_t>(threads - 1))
      throw std::invalid_argument("pin: expected threads - 1 = " + std::to_string(threads - 1) +
                                  " CPU numbers (one per worker; the calling thread is share 0) or none, got " +
                                  std::to_string(pin.size()));
    for (int c : pin)
      if (c < 0 || c >= kPoolCpus)
        throw std::invalid_argument("pin: CPU numbers must be in [0, " + std::to_string(kPoolCpus) + "), got " +
                                    std::to_string(c));
    workers_.reserve(static_cast<std::size_t>(threads - 1));
    try {
      for (int k = 1; k < threads; ++k) {
        workers_.emplace_back([this, k] { work(k); });
        if (!pin.empty()) pin_thread(workers_.back(), pin[static_cast<std::size_t>(k - 1)]);
      }
    } catch (...) {
      stop();
      throw;
    }
  }
  Pool(const Pool&) = delete;
  Pool& operator=(const Pool&) = delete;
  ~Pool() { stop(); }

  /// Shares of a job (the threads, the caller's included).
  int shares() const noexcept { return shares_; }
  /// Serial: run() does every share in turn on the calling thread (same split, same
  /// results bit for bit; the workers stay idle). For tests and as a fall-back.
  void set_serial(bool serial) noexcept { serial_.store(serial, std::memory_order_relaxed); }
  bool serial() const noexcept { return serial_.load(std::memory_order_relaxed); }

  /// Items [begin, end) of share s for n items in blocks of grain (see the file's note).
  static void share_range(std::size_t n, std::size_t grain, int shares, int s, std::size_t& begin,
                          std::size_t& end) noexcept {
    if (grain == 0) grain = 1;
    const std::size_t blocks = (n + grain - 1) / grain, S = static_cast<std::size_t>(shares);
    const std::size_t b0 = blocks * static_cast<std::size_t>(s) / S, b1 = blocks * static_cast<std::size_t>(s + 1) / S;
    begin = b0 * grain < n ? b0 * grain : n;
    end = b1 * grain < n ? b1 * grain : n;
  }

  /// Runs job over [0, n) split in shares (blocks of grain items), share 0 here; returns
  /// when all are done. A share with no items is not called. Nothing allocates or throws.
  void run(std::size_t n, PoolJob job, void* context, std::size_t grain = 1) const noexcept {
    if (shares_ == 1 || serial_.load(std::memory_order_relaxed)) {
      for (int s = 0; s < shares_; ++s) call(n, grain, s, job, context);
      return;
    }
    job_ = job, context_ = context, n_ = n, grain_ = grain;
    done_.store(0, std::memory_order_relaxed);
#if defined(FWFS_POOL_TRACE)
    const std::int64_t published = pool_trace_now();
    struct Report {  // hands the shares' times to the hook when run() returns
      const Pool& p;
      std::int64_t at;
      ~Report() {
        if (pool_trace_hook()) pool_trace_hook()(p.shares_, at, p.trace_start_, p.trace_end_);
      }
    } report{*this, published};
    epoch_.fetch_add(1, std::memory_order_release);
    trace_start_[0] = pool_trace_now();
    call(n, grain, 0, job, context);
    trace_end_[0] = pool_trace_now();
#else
    epoch_.fetch_add(1, std::memory_order_release);  // publishes the job's fields
    call(n, grain, 0, job, context);
#endif
    const int workers = shares_ - 1;
    ++barriers_;
    if (done_.load(std::memory_order_acquire) >= workers) return;  // no wait: the clock is not read
    const auto t0 = std::chrono::steady_clock::now();
    // the workers' shares end about when the caller's does; a worker still busy after
    // kLateSpins pauses has lost its core (an oversubscribed machine): the caller then
    // yields between looks, so that the worker can be scheduled on this core
    for (int i = 0; done_.load(std::memory_order_acquire) < workers; ++i) {
      if (i < kLateSpins)
        detail::cpu_relax();
      else
        std::this_thread::yield();
    }
    wait_ns_ += std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now() - t0).count();
  }

  /// Barriers so far: run() calls split over the workers (not the serial ones), and the
  /// time [ns] the calling thread spent waiting at them for the workers after its own
  /// share (the cost of the split: a worker late to start or with more work). Kept by
  /// the thread that calls run(), and to be read from it.
  std::uint64_t barriers() const noexcept { return barriers_; }
  std::int64_t barrier_wait_ns() const noexcept { return wait_ns_; }

  /// run() with a callable f(begin, end, share) (taken by reference: no copy, no allocation).
  template <class F>
  void for_each(std::size_t n, std::size_t grain, F& f) const noexcept {
    run(n, &invoke<F>, static_cast<void*>(&f), grain);
  }

 private:
  template <class F>
  static void invoke(void* f, std::size_t b, std::size_t e, int s) {
    (*static_cast<F*>(f))(b, e, s);
  }

  void call(std::size_t n, std::size_t grain, int s, PoolJob job, void* context) const noexcept {
    std::size_t b, e;
    share_range(n, grain, shares_, s, b, e);
    if (b < e) job(context, b, e, s);
  }

  static void pin_thread(std::thread& t, int cpu) {
#if defined(__linux__)
    cpu_set_t set;
    CPU_ZERO(&set);
    CPU_SET(cpu, &set);
    const int err = pthread_setaffinity_np(t.native_handle(), sizeof(set), &set);
    if (err != 0) throw std::invalid_argument("pin: cannot pin a worker to CPU " + std::to_string(cpu) +
                                              " (pthread_setaffinity_np error " + std::to_string(err) + ")");
#else
    (void)t;
    throw std::invalid_argument("pin: pinning workers needs Linux (got CPU " + std::to_string(cpu) + ")");
#endif
  }

  void work(int share) noexcept {
    using clock = std::chrono::steady_clock;
    std::uint64_t seen = 0;
    auto last = clock::now();
    for (;;) {
      const std::uint64_t e = epoch_.load(std::memory_order_acquire);
      if (e != seen) {
        seen = e;
        if (stop_.load(std::memory_order_relaxed)) return;
#if defined(FWFS_POOL_TRACE)
        trace_start_[share] = pool_trace_now();
        call(n_, grain_, share, job_, context_);
        trace_end_[share] = pool_trace_now();
#else
        call(n_, grain_, share, job_, context_);
#endif
        done_.fetch_add(1, std::memory_order_release);
        last = clock::now();
        continue;
      }
      // bounded spin: 256 pauses (~5-40 us) between looks at the clock
      for (int i = 0; i < 256 && epoch_.load(std::memory_order_relaxed) == seen; ++i) detail::cpu_relax();
      if (epoch_.load(std::memory_order_relaxed) != seen) continue;
      const auto idle = std::chrono::duration_cast<std::chrono::nanoseconds>(clock::now() - last).count();
      if (idle > kYieldNs)
        std::this_thread::sleep_for(std::chrono::nanoseconds(kSleepNs));
      else if (idle > kSpinNs)
        std::this_thread::yield();
    }
  }

  void stop() noexcept {
    stop_.store(true, std::memory_order_relaxed);
    epoch_.fetch_add(1, std::memory_order_release);
    for (auto& t : workers_)
      if (t.joinable()) t.join();
    workers_.clear();
  }

  int shares_;
  std::vector<std::thread> workers_;
  std::atomic<bool> serial_{false};
  std::atomic<bool> stop_{false};
  // the job, written by run() before the epoch's release and read by the workers after
  // their acquire of it
  mutable PoolJob job_ = nullptr;
  mutable void* context_ = nullptr;
  mutable std::size_t n_ = 0, grain_ = 1;
  mutable std::uint64_t barriers_ = 0;  // run()'s counters, the caller's (barriers(), barrier_wait_ns())
  mutable std::int64_t wait_ns_ = 0;
#if defined(FWFS_POOL_TRACE)
  mutable std::int64_t trace_start_[kMaxPoolThreads] = {}, trace_end_[kMaxPoolThreads] = {};
#endif
  alignas(64) mutable std::atomic<std::uint64_t> epoch_{0};
  alignas(64) mutable std::atomic<int> done_{0};
};

namespace detail {

/// f(begin, end, share) over [0, n) in blocks of grain, on the pool (serially as one
/// share when pool is null).
template <class F>
inline void parallel_for(const Pool* pool, std::size_t n, std::size_t grain, F&& f) noexcept {
  if (!pool || pool->shares() == 1) {
    if (n) f(std::size_t(0), n, 0);
    return;
  }
  pool->for_each(n, grain, f);
}

}  // namespace detail
}  // namespace fwfs
