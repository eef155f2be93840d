// fwfs/fft.hpp -- FFTW plans and aligned buffers for the real-time core.
//
// Plan, then execute: an Fft2 makes its FFTW plans once, in its constructor, on
// scratch buffers; forward()/backward() afterwards run a plan in place (or forward out
// of place, the input preserved) on any AlignedBuffer of the same size (FFTW's
// new-array execute), without allocating.
//
// Conventions: forward is the unnormalised DFT  X(k) = sum_x x(x) exp(-2 pi i k.x / N),
// backward the unnormalised inverse (exp(+...), no 1/N^2), as numpy's fft2 and
// N^2 * ifft2. Arrays are row-major (C order), rows = y, columns = x.
//
// Plan choice (docs/architecture.md, "Latency"): with a measuring planner (Measure and
// above) every transform is planned several ways and the fastest whose execution takes
// no heap memory is kept, timed on the spot: FFTW's 2-D plan without buffering, FFTW's
// unrestricted 2-D plan when none of its solvers allocates, and row and column passes
// each chosen among an FFTW batch plan and a pass buffered on the stack (FFTW's
// `dft-buffered` solver, often its fastest at N = 160, mallocs its buffer at every
// execution whatever its size; the stack-buffered pass does the same work in a
// fixed-size buffer of the caller's stack). Planner::Estimate plans once, without
// buffering, and times nothing.
//
// Thread safety: FFTW's planner is not thread-safe, so plan creation, destruction,
// thread set-up and wisdom I/O are serialised by one process-wide mutex; executing
// plans is thread-safe, so one Fft2 may be executed from several threads on
// different buffers.
#pragma once

#include <fftw3.h>

#include <complex>
#include <cstddef>
#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <limits>
#include <memory>
#include <vector>
#include <mutex>
#include <new>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>

#include "pool.hpp"

namespace fwfs {

/// FFTW planning effort. Measure and Patient plans beat Estimate at run time.
enum class Planner { Estimate, Measure, Patient, Exhaustive };

/// Options of the FFT plans of an operator. All defaults live here.
struct FftOptions {
  int threads = 1;                      ///< FFTW threads per transform [count, >= 1]
  Planner planner = Planner::Measure;   ///< planning effort
  std::string wisdom_file;              ///< wisdom read before and written after planning; "" = none
  bool prune = true;                    ///< pruned transforms of pupil-supported fields (docs/spec.md section 7)
};

namespace detail {

inline std::mutex& planner_mutex() {
  static std::mutex m;
  return m;
}

inline unsigned planner_flags(Planner p) {
  switch (p) {
    case Planner::Estimate: return FFTW_ESTIMATE;
    case Planner::Measure: return FFTW_MEASURE;
    case Planner::Patient: return FFTW_PATIENT;
    case Planner::Exhaustive: return FFTW_EXHAUSTIVE;
  }
  return FFTW_MEASURE;
}

template <class T>
struct fftw;

template <>
struct fftw<float> {
  using plan = fftwf_plan;
  using complex = fftwf_complex;
  static void* malloc(std::size_t bytes) { return fftwf_malloc(bytes); }
  static void free(void* p) { fftwf_free(p); }
  static plan plan_2d(int n0, int n1, complex* in, complex* out, int sign, unsigned flags) {
    return fftwf_plan_dft_2d(n0, n1, in, out, sign, flags);
  }
  static plan plan_many(int n, int howmany, complex* in, int istride, int idist, complex* out, int ostride,
                        int odist, int sign, unsigned flags) {
    return fftwf_plan_many_dft(1, &n, howmany, in, nullptr, istride, idist, out, nullptr, ostride, odist, sign, flags);
  }
  static void execute(plan p, complex* in, complex* out) { fftwf_execute_dft(p, in, out); }
  static void destroy(plan p) { fftwf_destroy_plan(p); }
  static int init_threads() { return fftwf_init_threads(); }
  static void plan_with_nthreads(int n) { fftwf_plan_with_nthreads(n); }
  static int import_wisdom(const char* f) { return fftwf_import_wisdom_from_filename(f); }
  static int export_wisdom(const char* f) { return fftwf_export_wisdom_to_filename(f); }
  static char* sprint(plan p) { return fftwf_sprint_plan(p); }
};

template <>
struct fftw<double> {
  using plan = fftw_plan;
  using complex = fftw_complex;
  static void* malloc(std::size_t bytes) { return fftw_malloc(bytes); }
  static void free(void* p) { fftw_free(p); }
  static plan plan_2d(int n0, int n1, complex* in, complex* out, int sign, unsigned flags) {
    return fftw_plan_dft_2d(n0, n1, in, out, sign, flags);
  }
  static plan plan_many(int n, int howmany, complex* in, int istride, int idist, complex* out, int ostride,
                        int odist, int sign, unsigned flags) {
    return fftw_plan_many_dft(1, &n, howmany, in, nullptr, istride, idist, out, nullptr, ostride, odist, sign, flags);
  }
  static void execute(plan p, complex* in, complex* out) { fftw_execute_dft(p, in, out); }
  static void destroy(plan p) { fftw_destroy_plan(p); }
  static int init_threads() { return fftw_init_threads(); }
  static void plan_with_nthreads(int n) { fftw_plan_with_nthreads(n); }
  static int import_wisdom(const char* f) { return fftw_import_wisdom_from_filename(f); }
  static int export_wisdom(const char* f) { return fftw_export_wisdom_to_filename(f); }
  static char* sprint(plan p) { return fftw_sprint_plan(p); }
};

/// Initialises FFTW threads for precision T once. Caller holds planner_mutex().
template <class T>
bool threads_ready_locked() {
  static const bool ok = fftw<T>::init_threads() != 0;
  return ok;
}

}  // namespace detail

/// A move-only heap buffer of n elements, aligned by fftw_malloc (SIMD alignment),
/// zero-initialised. All buffers an Fft2 executes on must come from here.
template <class E>
class AlignedBuffer {
 public:
  AlignedBuffer() = default;
  explicit AlignedBuffer(std::size_t n) : n_(n) {
    if (n == 0) return;
    p_ = static_cast<E*>(detail::fftw<double>::malloc(n * sizeof(E)));
    if (!p_) throw std::bad_alloc();
    for (std::size_t i = 0; i < n; ++i) new (p_ + i) E();
  }
  AlignedBuffer(const AlignedBuffer&) = delete;
  AlignedBuffer& operator=(const AlignedBuffer&) = delete;
  AlignedBuffer(AlignedBuffer&& o) noexcept : p_(std::exchange(o.p_, nullptr)), n_(std::exchange(o.n_, 0)) {}
  AlignedBuffer& operator=(AlignedBuffer&& o) noexcept {
    if (this != &o) {
      release();
      p_ = std::exchange(o.p_, nullptr);
      n_ = std::exchange(o.n_, 0);
    }
    return *this;
  }
  ~AlignedBuffer() { release(); }

  E* data() noexcept { return p_; }
  const E* data() const noexcept { return p_; }
  std::size_t size() const noexcept { return n_; }
  E& operator[](std::size_t i) noexcept { return p_[i]; }
  const E& operator[](std::size_t i) const noexcept { return p_[i]; }

 private:
  void release() noexcept {
    if (p_) detail::fftw<double>::free(p_);
    p_ = nullptr;
    n_ = 0;
  }
  E* p_ = nullptr;
  std::size_t n_ = 0;
};

namespace detail {
/// Planner set-up shared by the plan classes; caller holds planner_mutex().
template <class T>
unsigned begin_planning_locked(const FftOptions& opt) {
  if (opt.threads < 1) throw std::invalid_argument("FFT: threads must be >= 1, got " + std::to_string(opt.threads));
  if (!opt.wisdom_file.empty()) fftw<T>::import_wisdom(opt.wisdom_file.c_str());  // a missing file is fine
  if (threads_ready_locked<T>()) fftw<T>::plan_with_nthreads(opt.threads);
  // The flags of the planning effort alone: the callers add FFTW_NO_BUFFERING where a
  // plan must be made without FFTW's buffered solvers (which malloc at execution).
  return planner_flags(opt.planner);
}

/// See Fft2::may_allocate: does an FFTW plan description name a solver that may take
/// heap memory at execution? `real_size` is sizeof(T).
inline bool may_allocate(const std::string& description, std::size_t real_size) {
  for (const char* solver : {"buffered", "generic", "rader", "bluestein", "toms513"})
    if (description.find(solver) != std::string::npos) return true;
  // "(dft-directbuf/B-S ...": a buffer of B transforms of size S, complex, on the stack
  // up to FFTW's 64 KiB limit, on the heap above
  const std::string tag = "directbuf/";
  for (auto at = description.find(tag); at != std::string::npos; at = description.find(tag, at + 1)) {
    const char* p = description.c_str() + at + tag.size();
    char* end = nullptr;
    const unsigned long batch = std::strtoul(p, &end, 10);
    const unsigned long size = (end && *end == '-') ? std::strtoul(end + 1, nullptr, 10) : 0;
    if (batch * size * 2 * real_size > 64 * 1024) return true;
  }
  return false;
}

/// Appends FFTW's description of plan p to text.
template <class T>
void describe(typename fftw<T>::plan p, std::string& text) {
  char* t = fftw<T>::sprint(p);
  if (t) {
    text += t;
    text += "\n";
    std::free(t);
  }
}
}  // namespace detail

namespace detail {

/// Bytes of the buffer a stack-buffered pass takes on the caller's stack at execution
/// (FFTW keeps its own stack buffers under 64 KiB; half of that here).
constexpr std::size_t kStackBufferBytes = 32 * 1024;

/// Fills p[0..count) with bounded values (the candidates' timing input: a repeated
/// transform of garbage could reach denormals or overflow and time differently).
template <class C>
void fill_pattern(C* p, std::size_t count) noexcept {
  using T = typename C::value_type;
  for (std::size_t i = 0; i < count; ++i)
    p[i] = C(T(static_cast<double>((i * 7919u) % 101u) * 1e-2 - 0.5), T(static_cast<double>((i * 104729u) % 89u) * 1e-2 - 0.4));
}

/// Index of the fastest of `runs` (0 when none is clearly faster): the candidates are
/// timed interleaved, round after round, each round's runs after an untimed prepare(),
/// and each candidate's fastest round counts (interruptions by other processes only
/// add time, and hit all candidates alike). A later candidate replaces an earlier one
/// only when at least 2 % faster, so that ties keep the first (FFTW's own plan).
template <class Prepare>
std::size_t fastest_of(const std::vector<std::function<void()>>& runs, Prepare&& prepare, int rounds = 9) {
  using clock = std::chrono::steady_clock;
  std::vector<double> best(runs.size(), std::numeric_limits<double>::infinity());
  for (int r = 0; r < rounds; ++r)
    for (std::size_t i = 0; i < runs.size(); ++i) {
      prepare();
      const auto t0 = clock::now();
      runs[i]();
      runs[i]();
      best[i] = std::min(best[i], std::chrono::duration<double>(clock::now() - t0).count());
    }
  std::size_t k = 0;
  for (std::size_t i = 1; i < runs.size(); ++i)
    if (best[i] < 0.98 * best[k]) k = i;
  return k;
}

/// A pass's copy-out hook (docs/architecture.md, "Latency"): the pass hands every run
/// of `count` output elements that are adjacent in the output array to
/// store(dst, src, stride, count), which writes dst[0, count) from the transformed
/// values src[0], src[stride], ... -- the pass's stack buffer when it is stack-buffered
/// (the hook then works on values still in L1, in the copy a buffered pass makes
/// anyway), dst itself (stride 1) after a batch plan wrote its output. A hook may
/// compute anything from those values and from other arrays at the same positions
/// (dst's offset in the output array tells where), write other arrays, or not even
/// write dst (a hook that only sums). `kCopy`: the hook is a plain copy (nothing to do
/// after a batch plan). `kRowOrder`: the hook must see the output's rows, whole and in
/// increasing order (a running sum in reduce.hpp's block order): a 2-D plan (Plan2)
/// whose last pass is not its row pass then runs the hook over the rows after it.
template <class T>
struct CopyStore {
  static constexpr bool kCopy = true;
  static constexpr bool kRowOrder = false;
  void operator()(std::complex<T>* dst, const std::complex<T>* src, std::ptrdiff_t stride, int count) const noexcept {
    if (stride == 1) {
      if (dst != src) std::memcpy(static_cast<void*>(dst), src, sizeof(std::complex<T>) * static_cast<std::size_t>(count));
      return;
    }
    for (int k = 0; k < count; ++k) dst[k] = src[static_cast<std::ptrdiff_t>(k) * stride];
  }
};

/// dst = mul . src elementwise, `mul` of the output's layout (its element for dst at
/// mul + (dst - out)); in real arithmetic (std::complex's operator* checks for NaN and
/// does not vectorise).
template <class T>
struct MulStore {
  static constexpr bool kCopy = false;
  static constexpr bool kRowOrder = false;
  const std::complex<T>* mul;
  const std::complex<T>* out;
  void operator()(std::complex<T>* dst, const std::complex<T>* src, std::ptrdiff_t stride, int count) const noexcept {
    T* op = reinterpret_cast<T*>(dst);
    const T* mp = reinterpret_cast<const T*>(mul + (dst - out));
    const T* bp = reinterpret_cast<const T*>(src);
    const std::ptrdiff_t s = 2 * stride;
    for (int k = 0; k < count; ++k) {
      const T mr = mp[2 * k], mi = mp[2 * k + 1], br = bp[s * k], bi = bp[s * k + 1];
      op[2 * k] = mr * br - mi * bi;
      op[2 * k + 1] = mr * bi + mi * br;
    }
  }
};

/// One batch of `howmany` 1-D transforms of length n: element j of transform t at
/// in[t * idist + j * istride] to out[t * odist + j * ostride] (in == out: in place).
/// Executed either as one FFTW batch plan, or stack-buffered: chunks of B transforms
/// transformed by an FFTW plan from the input straight into a buffer on the stack
/// (B rows of n + skew elements), then copied to the output, which is what FFTW's
/// dft-buffered solver does with a malloc'ed buffer.
template <class T>
class Pass {
  using W = fftw<T>;
  using C = std::complex<T>;
  using WC = typename W::complex;

 public:
  Pass() = default;
  Pass(const Pass&) = delete;
  Pass& operator=(const Pass&) = delete;
  ~Pass() { destroy(); }

  /// Plans the pass on the scratch arrays in/out (caller holds planner_mutex()). With
  /// `choose`, the candidates are timed and the fastest that does not allocate kept;
  /// without, one FFTW plan without buffering. `preserve`: the input of an
  /// out-of-place pass is left unchanged. Returns false when FFTW made no plan.
  bool plan(int n, int howmany, C* in, int is, int id, C* out, int os, int od, int sign, unsigned flags, bool choose,
            bool preserve) {
    destroy();
    n_ = n, howmany_ = howmany, is_ = is, id_ = id, os_ = os, od_ = od;
    const bool in_place = in == out;
    const unsigned keep = (preserve && !in_place) ? FFTW_PRESERVE_INPUT : 0u;
    const std::size_t in_extent = static_cast<std::size_t>(n - 1) * is + static_cast<std::size_t>(howmany - 1) * id + 1;
    // candidate 0, the fallback: one batch plan without buffering (or, at sizes where
    // FFTW has none, e.g. large prime factors, its plan with buffering: may_allocate()
    // then says so)
    plan_ = many(n, howmany, in, is, id, out, os, od, sign, flags | FFTW_NO_BUFFERING | keep);
    if (!plan_) plan_ = many(n, howmany, in, is, id, out, os, od, sign, flags | keep);
    if (!plan_) return false;
    if (choose) {
      std::vector<std::unique_ptr<Pass>> candidates;
      // FFTW's unrestricted batch plan, when none of its solvers allocates
      if (auto p = many(n, howmany, in, is, id, out, os, od, sign, flags | keep)) {
        std::string d;
        describe<T>(p, d);
        if (may_allocate(d, sizeof(T))) {
          W::destroy(p);
        } else {
          candidates.push_back(std::make_unique<Pass>());
          candidates.back()->layout(n, howmany, is, id, os, od);
          candidates.back()->plan_ = p;
        }
      }
      // stack-buffered chunks of b transforms, buffer rows of n + skew
      for (int b : {4, 8, 16})
        for (int skew : {0, 6}) {
          const int d = n + skew;
          if (b > howmany || static_cast<std::size_t>(b) * d * sizeof(C) > kStackBufferBytes) continue;
          auto c = std::make_unique<Pass>();
          c->layout(n, howmany, is, id, os, od);
          if (c->plan_buffered(n, howmany, in, is, id, sign, flags, b, d)) candidates.push_back(std::move(c));
        }
      std::vector<std::function<void()>> runs{[&] { execute(in, out); }};
      for (const auto& c : candidates) runs.push_back([&, p = c.get()] { p->execute(in, out); });
      const std::size_t k = fastest_of(runs, [&] { fill_pattern(in, in_extent); });
      if (k > 0) swap(*candidates[k - 1]);  // the loser is destroyed with the candidates
    }
    describe_self();
    return true;
  }

  /// Runs the pass from in to out (the arrays' layout and alignment those of planning).
  /// With `mul` (an array of out's layout), out = mul . pass(in) elementwise: a
  /// stack-buffered pass multiplies while it copies its buffer out (no extra pass over
  /// the array); a batch plan multiplies its output afterwards.
  void execute(const C* in, C* out, const C* mul = nullptr) const noexcept {
    if (mul)
      run(in, out, MulStore<T>{mul, out});
    else
      run(in, out, CopyStore<T>{});
  }

  /// Runs the pass with a copy-out hook (see CopyStore): the output's adjacent runs in
  /// the pass's order (rows: the transforms in increasing order; columns: each chunk's
  /// rows in increasing order).
  template <class Store>
  void execute_store(const C* in, C* out, Store& store) const noexcept {
    run(in, out, store);
  }

  const std::string& description() const noexcept { return description_; }

  /// Destroys the plans (caller holds planner_mutex()).
  void destroy() noexcept {
    for (auto* p : {&plan_, &chunk_, &rest_}) {
      if (*p) W::destroy(*p);
      *p = nullptr;
    }
    b_ = 0;
  }

 private:
  static typename W::plan many(int n, int howmany, C* in, int is, int id, C* out, int os, int od, int sign,
                               unsigned flags) {
    return W::plan_many(n, howmany, reinterpret_cast<WC*>(in), is, id, reinterpret_cast<WC*>(out), os, od, sign, flags);
  }

  void layout(int n, int howmany, int is, int id, int os, int od) {
    n_ = n, howmany_ = howmany, is_ = is, id_ = id, os_ = os, od_ = od;
  }

  bool plan_buffered(int n, int howmany, C* in, int is, int id, int sign, unsigned flags, int b, int d) {
    b_ = b, d_ = d;
    // the plans are made on a heap buffer of the stack buffer's alignment (fftw_malloc
    // aligns to at least 16 bytes, the stack buffer to 64) and layout
    AlignedBuffer<C> buf(kStackBufferBytes / sizeof(C));
    // out of place into the buffer: the input is never written (in-place passes copy
    // back over it afterwards, out-of-place ones keep it)
    chunk_ = many(n, b, in, is, id, buf.data(), 1, d, sign, flags | FFTW_NO_BUFFERING | FFTW_PRESERVE_INPUT);
    const int rest = howmany % b;
    if (rest)
      rest_ = many(n, rest, in + static_cast<std::ptrdiff_t>(howmany - rest) * id, is, id, buf.data(), 1, d, sign,
                   flags | FFTW_NO_BUFFERING | FFTW_PRESERVE_INPUT);
    return chunk_ && (!rest || rest_);
  }

  // the pass, its output handed to store run by run (see CopyStore)
  template <class Store>
  void run(const C* in, C* out, Store&& store) const noexcept {
    auto* i = const_cast<WC*>(reinterpret_cast<const WC*>(in));
    if (!b_) {
      W::execute(plan_, i, reinterpret_cast<WC*>(out));
      if constexpr (!std::decay_t<Store>::kCopy) store_in_place(out, store);
      return;
    }
    alignas(64) unsigned char raw[kStackBufferBytes];
    C* buf = reinterpret_cast<C*>(raw);
    int t = 0;
    for (; t + b_ <= howmany_; t += b_) {
      W::execute(chunk_, i + static_cast<std::ptrdiff_t>(t) * id_, reinterpret_cast<WC*>(buf));
      copy_out(buf, out + static_cast<std::ptrdiff_t>(t) * od_, b_, store);
    }
    if (t < howmany_) {
      W::execute(rest_, i + static_cast<std::ptrdiff_t>(t) * id_, reinterpret_cast<WC*>(buf));
      copy_out(buf, out + static_cast<std::ptrdiff_t>(t) * od_, howmany_ - t, store);
    }
  }

  // a batch plan's output, handed to store in place, run by run
  template <class Store>
  void store_in_place(C* out, Store& store) const noexcept {
    if (os_ == 1) {
      for (int k = 0; k < howmany_; ++k) {
        C* o = out + static_cast<std::ptrdiff_t>(k) * od_;
        store(o, o, 1, n_);
      }
    } else if (od_ == 1) {
      for (int j = 0; j < n_; ++j) {
        C* o = out + static_cast<std::ptrdiff_t>(j) * os_;
        store(o, o, 1, howmany_);
      }
    } else {
      for (int k = 0; k < howmany_; ++k)
        for (int j = 0; j < n_; ++j) {
          C* o = out + static_cast<std::ptrdiff_t>(k) * od_ + static_cast<std::ptrdiff_t>(j) * os_;
          store(o, o, 1, 1);
        }
    }
  }

  // the buffer's `count` transforms to out through store
  template <class Store>
  void copy_out(const C* buf, C* out, int count, Store& store) const noexcept {
    if (od_ == 1) {  // adjacent transforms (columns of a row-major array): row by row
      for (int j = 0; j < n_; ++j) store(out + static_cast<std::ptrdiff_t>(j) * os_, buf + j, d_, count);
    } else if (os_ == 1) {  // contiguous transforms (rows)
      for (int k = 0; k < count; ++k)
        store(out + static_cast<std::ptrdiff_t>(k) * od_, buf + static_cast<std::ptrdiff_t>(k) * d_, 1, n_);
    } else {
      for (int k = 0; k < count; ++k)
        for (int j = 0; j < n_; ++j)
          store(out + static_cast<std::ptrdiff_t>(k) * od_ + static_cast<std::ptrdiff_t>(j) * os_,
                buf + static_cast<std::ptrdiff_t>(k) * d_ + j, 1, 1);
    }
  }

  void describe_self() {
    description_.clear();
    if (!b_) return describe<T>(plan_, description_);
    description_ = "(fwfs-stack-chunks-" + std::to_string(n_) + "-x" + std::to_string(howmany_) + "/" +
                   std::to_string(b_) + "-" + std::to_string(d_ - n_) + "\n";
    describe<T>(chunk_, description_);
    if (rest_) describe<T>(rest_, description_);
    description_ += ")\n";
  }

  void swap(Pass& o) noexcept {
    std::swap(plan_, o.plan_), std::swap(chunk_, o.chunk_), std::swap(rest_, o.rest_);
    std::swap(n_, o.n_), std::swap(howmany_, o.howmany_), std::swap(is_, o.is_), std::swap(id_, o.id_);
    std::swap(os_, o.os_), std::swap(od_, o.od_), std::swap(b_, o.b_), std::swap(d_, o.d_);
  }

  typename W::plan plan_ = nullptr, chunk_ = nullptr, rest_ = nullptr;
  int n_ = 0, howmany_ = 0, is_ = 0, id_ = 0, os_ = 0, od_ = 0;
  int b_ = 0, d_ = 0;  // chunk size and buffer row length of a stack-buffered pass (b_ = 0: one batch plan)
  std::string description_;
};

/// Transforms per block of a pass's split over a pool's shares when the transforms
/// are adjacent in memory (columns of a row-major array): a cache line of them, so that
/// no two shares write the same line.
template <class T>
constexpr std::size_t column_grain() noexcept {
  return 64 / sizeof(std::complex<T>) > 0 ? 64 / sizeof(std::complex<T>) : 1;
}

/// A Pass split over the shares of a pool: share s does the transforms
/// [t_s, t_{s+1}) (Pool::share_range of howmany in blocks of grain), each range its own
/// Pass, planned (and its candidates timed) at its own place in the array. One share: one
/// Pass, the plain pass. The split is fixed at planning; executing it with no pool runs
/// the shares in turn on the caller, with the same plans (the same bits).
template <class T>
class SplitPass {
  using C = std::complex<T>;

 public:
  /// Caller holds planner_mutex(). See Pass::plan; shares >= 1.
  bool plan(int shares, std::size_t grain, int n, int howmany, C* in, int is, int id, C* out, int os, int od,
            int sign, unsigned flags, bool choose, bool preserve) {
    destroy();
    shares_ = shares;
    parts_.resize(static_cast<std::size_t>(shares));
    in_at_.assign(static_cast<std::size_t>(shares), 0);
    out_at_.assign(static_cast<std::size_t>(shares), 0);
    description_.clear();
    for (int s = 0; s < shares; ++s) {
      std::size_t b, e;
      Pool::share_range(static_cast<std::size_t>(howmany), grain, shares, s, b, e);
      if (b == e) continue;
      const auto t = static_cast<std::ptrdiff_t>(b);
      auto part = std::make_unique<Pass<T>>();
      if (!part->plan(n, static_cast<int>(e - b), in + t * id, is, id, out + t * od, os, od, sign, flags, choose,
                      preserve))
        return false;
      in_at_[static_cast<std::size_t>(s)] = t * id, out_at_[static_cast<std::size_t>(s)] = t * od;
      description_ += part->description();
      parts_[static_cast<std::size_t>(s)] = std::move(part);
    }
    if (shares > 1) description_ = "(fwfs-shares-" + std::to_string(shares) + "\n" + description_ + ")\n";
    return true;
  }

  int shares() const noexcept { return shares_; }

  /// Runs the pass from in to out (times mul, see Pass::execute) on the pool's shares
  /// (pool->shares() must be shares(); null: every share here, in turn).
  void execute(const Pool* pool, const C* in, C* out, const C* mul = nullptr) const noexcept {
    if (shares_ == 1 || !pool) {
      for (int s = 0; s < shares_; ++s) execute_share(s, in, out, mul);
      return;
    }
    Job job{this, in, out, mul};
    pool->run(static_cast<std::size_t>(shares_), &Job::run, &job, 1);
  }

  /// Share s of the pass alone.
  void execute_share(int s, const C* in, C* out, const C* mul) const noexcept {
    const auto k = static_cast<std::size_t>(s);
    if (const Pass<T>* p = parts_[k].get()) p->execute(in + in_at_[k], out + out_at_[k], mul ? mul + out_at_[k] : nullptr);
  }

  /// The pass with a copy-out hook (see CopyStore and Pass::execute_store): the shares
  /// in turn without a pool (each share's runs in its order, shares in increasing
  /// order: for a row pass, the rows in increasing order); on the pool's shares
  /// concurrently (store must then take disjoint runs from several threads at once).
  template <class Store>
  void execute_store(const Pool* pool, const C* in, C* out, Store& store) const noexcept {
    if (shares_ == 1 || !pool) {
      for (int s = 0; s < shares_; ++s) store_share(s, in, out, store);
      return;
    }
    StoreJob<Store> job{this, in, out, &store};
    pool->run(static_cast<std::size_t>(shares_), &StoreJob<Store>::run, &job, 1);
  }

  const std::string& description() const noexcept { return description_; }

  /// Caller holds planner_mutex().
  void destroy() noexcept {
    for (auto& p : parts_)
      if (p) p->destroy();
    parts_.clear();
  }

 private:
  struct Job {
    const SplitPass* self;
    const C* in;
    C* out;
    const C* mul;
    static void run(void* c, std::size_t b, std::size_t e, int) {
      const Job& j = *static_cast<const Job*>(c);
      for (std::size_t s = b; s < e; ++s) j.self->execute_share(static_cast<int>(s), j.in, j.out, j.mul);
    }
  };

  template <class Store>
  void store_share(int s, const C* in, C* out, Store& store) const noexcept {
    const auto k = static_cast<std::size_t>(s);
    if (const Pass<T>* p = parts_[k].get()) p->execute_store(in + in_at_[k], out + out_at_[k], store);
  }
  template <class Store>
  struct StoreJob {
    const SplitPass* self;
    const C* in;
    C* out;
    Store* store;
    static void run(void* c, std::size_t b, std::size_t e, int) {
      const StoreJob& j = *static_cast<const StoreJob*>(c);
      for (std::size_t s = b; s < e; ++s) j.self->store_share(static_cast<int>(s), j.in, j.out, *j.store);
    }
  };

  int shares_ = 1;
  std::vector<std::unique_ptr<Pass<T>>> parts_;  // null for a share with no transforms
  std::vector<std::ptrdiff_t> in_at_, out_at_;
  std::string description_;
};

/// One 2-D transform of n0 x n1 (rows x columns), in -> out (in == out: in place):
/// FFTW's 2-D plan, or a row pass then a column pass in place on out (SplitPass). Split
/// over shares > 1 (a pool's threads), it is always the two passes, each split: the rows
/// into bands of rows, the columns into bands of columns, the pool's barrier between.
template <class T>
class Plan2 {
  using W = fftw<T>;
  using C = std::complex<T>;
  using WC = typename W::complex;

 public:
  Plan2() = default;
  Plan2(const Plan2&) = delete;
  Plan2& operator=(const Plan2&) = delete;
  ~Plan2() { destroy(); }

  /// Caller holds planner_mutex(). See Pass::plan for `choose` and `preserve`.
  /// cols_first: the column pass first, then the row pass (Fft2's backward transform: see
  /// Fft2's note on the split passes' orientation; on one thread, when passes are chosen,
  /// so that a copy-out hook sees the rows in the last pass: execute_store).
  bool plan(int n0, int n1, C* in, C* out, int sign, unsigned flags, bool choose, bool preserve, int shares = 1,
            bool cols_first = false) {
    destroy();
    nn_ = static_cast<std::size_t>(n0) * n1;
    n1_ = static_cast<std::size_t>(n1);
    const bool in_place = in == out;
    const unsigned keep = (preserve && !in_place) ? FFTW_PRESERVE_INPUT : 0u;
    auto* i = reinterpret_cast<WC*>(in);
    auto* o = reinterpret_cast<WC*>(out);
    if (shares > 1) {
      cols_first_ = cols_first;
      const bool ok = cols_first ? cols_.plan(shares, column_grain<T>(), n0, n1, in, n1, 1, out, n1, 1, sign, flags,
                                              choose, preserve) &&
                                       rows_.plan(shares, 1, n1, n0, out, 1, n1, out, 1, n1, sign, flags, choose, false)
                                 : plan_passes(rows_, cols_, shares, n0, n1, in, out, sign, flags, choose, preserve);
      if (!ok) return false;
      passes_ = true;
    } else {
      p2_ = W::plan_2d(n0, n1, i, o, sign, flags | FFTW_NO_BUFFERING | keep);
      if (!p2_) return false;
    }
    if (choose && shares == 1) {
      // FFTW's unrestricted 2-D plan, when no solver of it allocates
      typename W::plan best2 = W::plan_2d(n0, n1, i, o, sign, flags | keep);
      if (best2) {
        std::string d;
        describe<T>(best2, d);
        if (may_allocate(d, sizeof(T))) W::destroy(best2), best2 = nullptr;
      }
      // a row pass, then a column pass in place, each the fastest of its candidates
      // (cols_first: the column pass, then the row pass, so that a copy-out hook that
      // wants the rows in order sees them in the last pass's copy: Fft2's backward)
      SplitPass<T> rows, cols;
      const bool passes =
          cols_first ? cols.plan(1, column_grain<T>(), n0, n1, in, n1, 1, out, n1, 1, sign, flags, true, preserve) &&
                           rows.plan(1, 1, n1, n0, out, 1, n1, out, 1, n1, sign, flags, true, false)
                     : plan_passes(rows, cols, 1, n0, n1, in, out, sign, flags, true, preserve);
      std::vector<std::function<void()>> runs{[&] { W::execute(p2_, i, o); }};
      if (best2) runs.push_back([&] { W::execute(best2, i, o); });
      if (passes && cols_first) runs.push_back([&] { cols.execute(nullptr, in, out), rows.execute(nullptr, out, out); });
      else if (passes) runs.push_back([&] { rows.execute(nullptr, in, out), cols.execute(nullptr, out, out); });
      const std::size_t nn = static_cast<std::size_t>(n0) * n1;
      const std::size_t k = fastest_of(runs, [&] { fill_pattern(in, nn); });
      if (k > 0) W::destroy(p2_), p2_ = nullptr;
      if (k == 1 && best2) {
        p2_ = std::exchange(best2, nullptr);
      } else if (k > 0) {
        std::swap(rows_, rows), std::swap(cols_, cols);
        passes_ = true;
        cols_first_ = cols_first;
      }
      if (best2) W::destroy(best2);
      rows.destroy(), cols.destroy();
    }
    description_.clear();
    if (p2_)
      describe<T>(p2_, description_);
    else if (cols_first_)
      description_ = "(fwfs-column-row-passes\n" + cols_.description() + rows_.description() + ")\n";
    else
      description_ = "(fwfs-row-column-passes\n" + rows_.description() + cols_.description() + ")\n";
    return true;
  }

  /// out = transform(in), times mul elementwise when given (see Pass::execute); the
  /// passes on the pool's shares when the plan was split (pool null: in turn here).
  void execute(const C* in, C* out, const C* mul = nullptr, const Pool* pool = nullptr) const noexcept {
    if (p2_) {
      W::execute(p2_, const_cast<WC*>(reinterpret_cast<const WC*>(in)), reinterpret_cast<WC*>(out));
      if (mul) {
        T* o = reinterpret_cast<T*>(out);
        const T* m = reinterpret_cast<const T*>(mul);
        for (std::size_t j = 0; j < nn_; ++j) {
          const T mr = m[2 * j], mi = m[2 * j + 1], br = o[2 * j], bi = o[2 * j + 1];
          o[2 * j] = mr * br - mi * bi;
          o[2 * j + 1] = mr * bi + mi * br;
        }
      }
    } else if (cols_first_) {
      cols_.execute(pool, in, out);
      rows_.execute(pool, out, out, mul);
    } else {
      rows_.execute(pool, in, out);
      cols_.execute(pool, out, out, mul);
    }
  }

  /// out = transform(in), its output handed to a copy-out hook (see CopyStore): in the
  /// last pass's copy out of its stack buffer when that pass is stack-buffered, else
  /// over the output after the transform. With Store::kRowOrder the hook sees the rows,
  /// whole and in increasing order (the shares' rows concurrently with a pool): in the
  /// last pass when that is the row pass (cols_first), else in a pass after.
  template <class Store>
  void execute_store(const C* in, C* out, Store& store, const Pool* pool = nullptr) const noexcept {
    if (p2_) {
      W::execute(p2_, const_cast<WC*>(reinterpret_cast<const WC*>(in)), reinterpret_cast<WC*>(out));
      for (std::size_t r = 0; r < nn_; r += n1_) store(out + r, out + r, 1, static_cast<int>(n1_));
    } else if (cols_first_) {
      cols_.execute(pool, in, out);
      rows_.execute_store(pool, out, out, store);
    } else if constexpr (Store::kRowOrder) {
      rows_.execute(pool, in, out);
      cols_.execute(pool, out, out);
      for (std::size_t r = 0; r < nn_; r += n1_) store(out + r, out + r, 1, static_cast<int>(n1_));
    } else {
      rows_.execute(pool, in, out);
      cols_.execute_store(pool, out, out, store);
    }
  }

  const std::string& description() const noexcept { return description_; }

  void destroy() noexcept {
    if (p2_) W::destroy(p2_);
    p2_ = nullptr;
    rows_.destroy(), cols_.destroy();
    passes_ = false;
    cols_first_ = false;
  }

 private:
  static bool plan_passes(SplitPass<T>& rows, SplitPass<T>& cols, int shares, int n0, int n1, C* in, C* out,
                          int sign, unsigned flags, bool choose, bool preserve) {
    return rows.plan(shares, 1, n1, n0, in, 1, n1, out, 1, n1, sign, flags, choose, preserve) &&
           cols.plan(shares, column_grain<T>(), n0, n1, out, n1, 1, out, n1, 1, sign, flags, choose, false);
  }

  typename W::plan p2_ = nullptr;
  SplitPass<T> rows_, cols_;
  bool passes_ = false;
  bool cols_first_ = false;  // passes: the column pass first
  std::size_t nn_ = 0, n1_ = 0;
  std::string description_;
};

}  // namespace detail

/// In-place 2-D complex FFT of n0 x n1 (rows x columns), planned once.
///
/// Split over a pool (shares > 1), every transform is a row pass in bands of rows and a
/// column pass in bands of columns, and the order of the two passes is chosen so that
/// each share's data stays in its core's cache across transforms: the forward transform
/// runs rows then columns (it takes a field in row bands, as the pointwise passes over
/// the flat array leave it, and leaves its spectrum in column bands), the backward
/// columns then rows (it takes the spectrum in the forward's column bands and leaves the
/// field in row bands). A forward-backward pair then moves a quarter of the array
/// between the two cores twice (the one exchange a 2-D transform cannot avoid, once
/// per transform), where rows-then-columns both ways moved it four times: measured with
/// bench/nope_split.cpp, a column pass over data the other core wrote took 1.5-1.7x its
/// time over its own (README, "Latency against FFTW's best plan").
template <class T>
class Fft2 {
  using W = detail::fftw<T>;

 public:
  using complex = std::complex<T>;

  /// pool: the threads the transforms are split over (its shares fix the plans' split;
  /// it must outlive the Fft2); null: one thread.
  Fft2(int n0, int n1, const FftOptions& opt = {}, const Pool* pool = nullptr) : n0_(n0), n1_(n1), pool_(pool) {
    if (n0 < 1 || n1 < 1) throw std::invalid_argument("Fft2: sizes must be >= 1");
    AlignedBuffer<complex> scratch(static_cast<std::size_t>(n0) * n1), scratch2(static_cast<std::size_t>(n0) * n1);
    complex* s = scratch.data();
    complex* s2 = scratch2.data();
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    // Planning with MEASURE and above overwrites the scratch array; that is why plans
    // are made on a scratch buffer and not on the caller's data.
    const unsigned flags = detail::begin_planning_locked<T>(opt);
    const bool choose = opt.planner != Planner::Estimate;
    // out of place, input preserved (FFTW's default for complex transforms)
    const int shares = pool ? pool->shares() : 1;
    if (!fwd_.plan(n0, n1, s, s, FFTW_FORWARD, flags, choose, false, shares) ||
        !bwd_.plan(n0, n1, s, s, FFTW_BACKWARD, flags, choose, false, shares, /*cols_first=*/true) ||
        !fwd_oop_.plan(n0, n1, s, s2, FFTW_FORWARD, flags, choose, true, shares)) {
      destroy_locked();
      throw std::runtime_error("Fft2: FFTW could not make a plan");
    }
    if (!opt.wisdom_file.empty()) W::export_wisdom(opt.wisdom_file.c_str());
    for (const auto* p : {&fwd_, &bwd_, &fwd_oop_}) description_ += p->description();
  }
  Fft2(const Fft2&) = delete;
  Fft2& operator=(const Fft2&) = delete;
  ~Fft2() {
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    destroy_locked();
  }

  int rows() const noexcept { return n0_; }
  int cols() const noexcept { return n1_; }

  /// The description of the forward, backward and out-of-place forward plans: FFTW's
  /// (fftw_sprint_plan), inside "(fwfs-row-column-passes ...)" and
  /// "(fwfs-stack-chunks-n-xhowmany/B-skew ...)" where a plan is made of passes.
  const std::string& description() const noexcept { return description_; }

  /// True when a plan uses an FFTW solver that may take heap memory at execution: a
  /// buffered solver (dft-buffered mallocs its buffer at every execution, whatever its
  /// size), a direct codelet whose buffer exceeds FFTW's 64 KiB stack limit, the
  /// generic, Rader and Bluestein solvers of large prime factors, the TOMS 513
  /// transpose. The planner never keeps such a plan at FFT-friendly sizes; sizes with
  /// prime factors > 7 may keep one. Real-time code should pick N so that this is false
  /// (tests/cpp counts the allocations of every plan's execution against this).
  bool may_allocate() const { return detail::may_allocate(description_, sizeof(T)); }

  /// Forward unnormalised DFT, in place. `data` must come from an AlignedBuffer.
  /// forward_times: data = mul . F(data), `mul` (rows() * cols(), an AlignedBuffer): the product is
  /// taken in the last pass's copy out of its stack buffer when the plan is made of
  /// stack-buffered passes, else in a pass after the transform.
  void forward(complex* data) const noexcept { fwd_.execute(data, data, nullptr, pool_); }
  void forward_times(complex* data, const complex* mul) const noexcept { fwd_.execute(data, data, mul, pool_); }
  /// Backward unnormalised DFT (no 1/N^2), in place.
  void backward(complex* data) const noexcept { bwd_.execute(data, data, nullptr, pool_); }
  /// backward(data) with a copy-out hook (detail::CopyStore; Plan2::execute_store):
  /// data = F^-1(data) handed to store run by run (store writes data or not).
  template <class Store>
  void backward_store(complex* data, Store& store) const noexcept {
    bwd_.execute_store(data, data, store, pool_);
  }
  /// Forward unnormalised DFT from `in` (left unchanged) to `out`, both AlignedBuffers.
  void forward(const complex* in, complex* out) const noexcept { fwd_oop_.execute(in, out, nullptr, pool_); }
  /// out = mul . F(in), `in` left unchanged (see forward_times(data, mul)).
  void forward_times(const complex* in, complex* out, const complex* mul) const noexcept {
    fwd_oop_.execute(in, out, mul, pool_);
  }
  /// The pool the transforms run on (null: the calling thread).
  const Pool* pool() const noexcept { return pool_; }

 private:
  void destroy_locked() noexcept {
    fwd_.destroy();
    bwd_.destroy();
    fwd_oop_.destroy();
  }
  int n0_, n1_;
  const Pool* pool_;
  std::string description_;
  detail::Plan2<T> fwd_, bwd_, fwd_oop_;
};

/// The 2-D transforms of a field supported on a box (rows [r0, r1), columns
/// [c0, c1)) of an n x n grid, pruned (docs/spec.md section 7): forward() of such a field runs
/// the column transforms of the box's columns only, then every row; backward_rows()
/// runs every column, then only the rows of the box, so its result is right on those
/// rows alone. Equal to the full transform to rounding (tests compare both paths).
/// Each pass is chosen as Fft2's passes are (detail::Pass). Split over a pool, forward()
/// runs the box's rows first, then every column instead (the orientation of Fft2's split
/// forward, which keeps each share's data in its core's cache: see Fft2's note).
/// forward() stages its first pass in a buffer of its own whose columns (rows) outside the
/// box are zero once and for all (the second pass reads them from there, out of place:
/// no zeroing per call); a PrunedFft2 is therefore not re-entrant (one per thread, as its
/// Sensor).
template <class T>
class PrunedFft2 {
 public:
  using complex = std::complex<T>;

  /// pool: as Fft2's (the passes split over its shares).
  PrunedFft2(int n, int r0, int r1, int c0, int c1, const FftOptions& opt = {}, const Pool* pool = nullptr)
      : n_(n), r0_(r0), r1_(r1), c0_(c0), c1_(c1), pool_(pool) {
    if (n < 1 || r0 < 0 || r1 > n || r0 >= r1 || c0 < 0 || c1 > n || c0 >= c1)
      throw std::invalid_argument("PrunedFft2: the box must lie inside the grid");
    const std::size_t nn = static_cast<std::size_t>(n) * n;
    AlignedBuffer<complex> a(nn), b(nn);
    complex* x = a.data();
    complex* y = b.data();
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    const unsigned flags = detail::begin_planning_locked<T>(opt);
    const bool choose = opt.planner != Planner::Estimate;
    const std::size_t row0 = static_cast<std::size_t>(r0) * n;
    // forward: columns c0..c1 along y, out of place (input preserved), then all rows in place
    // backward: all columns in place, then rows r0..r1 in place
    const int S = pool ? pool->shares() : 1;
    const std::size_t cg = detail::column_grain<T>();
    // the second pass reads the staging buffer out of place and must leave it as it is
    // (outside the box it stays zero): planned with the input preserved. Split over a
    // pool (S > 1) the forward runs the box's rows first, then every column (the field
    // comes in row bands and its spectrum leaves in column bands, as Fft2's split forward:
    // see Fft2's note); on one thread the box's columns first, then every row (a row pass
    // is cheaper than a column pass, so the full pass is the row pass).
    rows_first_ = S > 1;
    const bool fwd_ok =
        rows_first_
            ? rows_fwd_.plan(S, 1, n, r1 - r0, x + row0, 1, n, y + row0, 1, n, FFTW_FORWARD, flags, choose, true) &&
                  cols_fwd_.plan(S, cg, n, n, y, n, 1, x, n, 1, FFTW_FORWARD, flags, choose, true)
            : cols_fwd_.plan(S, cg, n, c1 - c0, x + c0, n, 1, y + c0, n, 1, FFTW_FORWARD, flags, choose, true) &&
                  rows_fwd_.plan(S, 1, n, n, y, 1, n, x, 1, n, FFTW_FORWARD, flags, choose, true);
    if (!fwd_ok ||
        !cols_bwd_.plan(S, cg, n, n, y, n, 1, y, n, 1, FFTW_BACKWARD, flags, choose, false) ||
        !rows_bwd_.plan(S, 1, n, r1 - r0, y + row0, 1, n, y + row0, 1, n, FFTW_BACKWARD, flags, choose, false)) {
      destroy_locked();
      throw std::runtime_error("PrunedFft2: FFTW could not make a plan");
    }
    if (!opt.wisdom_file.empty()) detail::fftw<T>::export_wisdom(opt.wisdom_file.c_str());
    if (rows_first_)
      for (const auto* p : {&rows_fwd_, &cols_fwd_}) description_ += p->description();
    else
      for (const auto* p : {&cols_fwd_, &rows_fwd_}) description_ += p->description();
    for (const auto* p : {&cols_bwd_, &rows_bwd_}) description_ += p->description();
    stage_ = AlignedBuffer<complex>(nn);  // zero; the first pass writes the box's columns (rows) only
  }
  PrunedFft2(const PrunedFft2&) = delete;
  PrunedFft2& operator=(const PrunedFft2&) = delete;
  ~PrunedFft2() {
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    destroy_locked();
  }

  const std::string& description() const noexcept { return description_; }
  bool may_allocate() const { return detail::may_allocate(description_, sizeof(T)); }

  /// out = F(in) for `in` zero outside the box (in is left unchanged); with `mul` (n*n,
  /// an AlignedBuffer), out = mul . F(in), the product taken in the second pass's copy
  /// out of its stack buffer (the row pass on one thread, the column pass split) when the
  /// pass is stack-buffered (no pass of its own).
  void forward(const complex* in, complex* out, const complex* mul = nullptr) const noexcept {
    complex* stage = stage_.data();
    if (rows_first_) {
      const std::size_t row0 = static_cast<std::size_t>(r0_) * n_;
      rows_fwd_.execute(pool_, in + row0, stage + row0);
      cols_fwd_.execute(pool_, stage, out, mul);
      return;
    }
    cols_fwd_.execute(pool_, in + c0_, stage + c0_);
    rows_fwd_.execute(pool_, stage, out, mul);
  }

  /// data = F^-1(data) (unnormalised), in place, right on the box's rows only.
  void backward_rows(complex* data) const noexcept {
    cols_bwd_.execute(pool_, data, data);
    complex* rows = data + static_cast<std::size_t>(r0_) * n_;
    rows_bwd_.execute(pool_, rows, rows);
  }

 private:
  void destroy_locked() noexcept {
    for (auto* p : {&cols_fwd_, &rows_fwd_, &cols_bwd_, &rows_bwd_}) p->destroy();
  }
  int n_, r0_, r1_, c0_, c1_;
  const Pool* pool_;
  std::string description_;
  detail::SplitPass<T> cols_fwd_, rows_fwd_, cols_bwd_, rows_bwd_;
  bool rows_first_ = false;  // forward: the box's rows, then every column (split over a pool)
  // forward's first pass; zero outside the box's columns (one thread) or rows (split)
  mutable AlignedBuffer<complex> stage_;
};

/// FFTW's own best in-place 2-D plan of n x n for the planning effort, with no flag
/// restriction: the floor the benchmarks compare the core's transforms with. Not for
/// real-time use: its solvers may allocate at execution (allocates() says whether the
/// description names one).
template <class T>
class FftwReference {
  using W = detail::fftw<T>;
  using WC = typename W::complex;

 public:
  using complex = std::complex<T>;
  FftwReference(int n, Planner planner = Planner::Measure) : buf_(static_cast<std::size_t>(n) * n) {
    if (n < 1) throw std::invalid_argument("FftwReference: n must be >= 1");
    auto* b = reinterpret_cast<WC*>(buf_.data());
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    if (detail::threads_ready_locked<T>()) W::plan_with_nthreads(1);
    fwd_ = W::plan_2d(n, n, b, b, FFTW_FORWARD, detail::planner_flags(planner));
    bwd_ = W::plan_2d(n, n, b, b, FFTW_BACKWARD, detail::planner_flags(planner));
    if (!fwd_ || !bwd_) {
      if (fwd_) W::destroy(fwd_);
      if (bwd_) W::destroy(bwd_);
      throw std::runtime_error("FftwReference: FFTW could not make a plan");
    }
    detail::describe<T>(fwd_, description_);
    detail::describe<T>(bwd_, description_);
  }
  FftwReference(const FftwReference&) = delete;
  FftwReference& operator=(const FftwReference&) = delete;
  ~FftwReference() {
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    W::destroy(fwd_);
    W::destroy(bwd_);
  }
  /// The transforms in place on the owned buffer (zeros, as the core's benchmark
  /// transforms: FFT time does not depend on the values short of denormals).
  void forward() noexcept { W::execute(fwd_, reinterpret_cast<WC*>(buf_.data()), reinterpret_cast<WC*>(buf_.data())); }
  void backward() noexcept { W::execute(bwd_, reinterpret_cast<WC*>(buf_.data()), reinterpret_cast<WC*>(buf_.data())); }
  const std::string& description() const noexcept { return description_; }
  bool allocates() const { return detail::may_allocate(description_, sizeof(T)); }

 private:
  AlignedBuffer<complex> buf_;
  typename W::plan fwd_ = nullptr, bwd_ = nullptr;
  std::string description_;
};

}  // namespace fwfs
