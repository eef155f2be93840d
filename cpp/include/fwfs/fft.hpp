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
// Thread safety: FFTW's planner is not thread-safe, so plan creation, destruction,
// thread set-up and wisdom I/O are serialised by one process-wide mutex; executing
// plans is thread-safe, so one Fft2 may be executed from several threads on
// different buffers.
#pragma once

#include <fftw3.h>

#include <complex>
#include <cstddef>
#include <algorithm>
#include <cstdlib>
#include <mutex>
#include <new>
#include <stdexcept>
#include <string>
#include <utility>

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
  // FFTW_NO_BUFFERING: buffered solvers allocate scratch on every execution, which a
  // real-time call must not do (seen with MEASURE plans in double precision).
  return planner_flags(opt.planner) | FFTW_NO_BUFFERING;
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

/// In-place 2-D complex FFT of n0 x n1 (rows x columns), planned once.
template <class T>
class Fft2 {
  using W = detail::fftw<T>;

 public:
  using complex = std::complex<T>;

  Fft2(int n0, int n1, const FftOptions& opt = {}) : n0_(n0), n1_(n1) {
    if (n0 < 1 || n1 < 1) throw std::invalid_argument("Fft2: sizes must be >= 1");
    AlignedBuffer<complex> scratch(static_cast<std::size_t>(n0) * n1), scratch2(static_cast<std::size_t>(n0) * n1);
    auto* s = reinterpret_cast<typename W::complex*>(scratch.data());
    auto* s2 = reinterpret_cast<typename W::complex*>(scratch2.data());
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    // Planning with MEASURE and above overwrites the scratch array; that is why plans
    // are made on a scratch buffer and not on the caller's data.
    const unsigned flags = detail::begin_planning_locked<T>(opt);
    fwd_ = W::plan_2d(n0, n1, s, s, FFTW_FORWARD, flags);
    bwd_ = W::plan_2d(n0, n1, s, s, FFTW_BACKWARD, flags);
    // out of place, input preserved (FFTW's default for complex transforms)
    fwd_oop_ = W::plan_2d(n0, n1, s, s2, FFTW_FORWARD, flags | FFTW_PRESERVE_INPUT);
    if (!fwd_ || !bwd_ || !fwd_oop_) {
      destroy_locked();
      throw std::runtime_error("Fft2: FFTW could not make a plan");
    }
    if (!opt.wisdom_file.empty()) W::export_wisdom(opt.wisdom_file.c_str());
    for (auto p : {fwd_, bwd_, fwd_oop_}) detail::describe<T>(p, description_);
  }
  Fft2(const Fft2&) = delete;
  Fft2& operator=(const Fft2&) = delete;
  ~Fft2() {
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    destroy_locked();
  }

  int rows() const noexcept { return n0_; }
  int cols() const noexcept { return n1_; }

  /// FFTW's description of the forward and backward plans (fftw_sprint_plan).
  const std::string& description() const noexcept { return description_; }

  /// True when a plan uses an FFTW solver that may take heap memory at execution: a
  /// buffered direct codelet whose buffer exceeds FFTW's 64 KiB stack limit, the
  /// generic, Rader and Bluestein solvers of large prime factors, the TOMS 513
  /// transpose. FFTW_NO_BUFFERING removes the other buffered solvers; sizes with prime
  /// factors > 7 and some measured plans (e.g. double 128^2) keep one. Real-time code
  /// should pick N so that this is false (tests/cpp checks that every plan that
  /// allocated is flagged here).
  bool may_allocate() const { return detail::may_allocate(description_, sizeof(T)); }

  /// Forward unnormalised DFT, in place. `data` must come from an AlignedBuffer.
  void forward(complex* data) const noexcept { run(fwd_, data); }
  /// Backward unnormalised DFT (no 1/N^2), in place.
  void backward(complex* data) const noexcept { run(bwd_, data); }
  /// Forward unnormalised DFT from `in` (left unchanged) to `out`, both AlignedBuffers.
  void forward(const complex* in, complex* out) const noexcept {
    W::execute(fwd_oop_, const_cast<typename W::complex*>(reinterpret_cast<const typename W::complex*>(in)),
               reinterpret_cast<typename W::complex*>(out));
  }

 private:
  void run(typename W::plan p, complex* data) const noexcept {
    auto* d = reinterpret_cast<typename W::complex*>(data);
    W::execute(p, d, d);
  }
  void destroy_locked() noexcept {
    if (fwd_) W::destroy(fwd_);
    if (bwd_) W::destroy(bwd_);
    if (fwd_oop_) W::destroy(fwd_oop_);
    fwd_ = bwd_ = fwd_oop_ = nullptr;
  }
  int n0_, n1_;
  std::string description_;
  typename W::plan fwd_ = nullptr;
  typename W::plan bwd_ = nullptr;
  typename W::plan fwd_oop_ = nullptr;
};

/// The 2-D transforms of a field supported on a box (rows [r0, r1), columns
/// [c0, c1)) of an n x n grid, pruned (docs/spec.md section 7): forward() of such a field runs
/// the column transforms of the box's columns only, then every row; backward_rows()
/// runs every column, then only the rows of the box, so its result is right on those
/// rows alone. Equal to the full transform to rounding (tests compare both paths).
template <class T>
class PrunedFft2 {
  using W = detail::fftw<T>;

 public:
  using complex = std::complex<T>;

  PrunedFft2(int n, int r0, int r1, int c0, int c1, const FftOptions& opt = {})
      : n_(n), r0_(r0), r1_(r1), c0_(c0), c1_(c1) {
    if (n < 1 || r0 < 0 || r1 > n || r0 >= r1 || c0 < 0 || c1 > n || c0 >= c1)
      throw std::invalid_argument("PrunedFft2: the box must lie inside the grid");
    const std::size_t nn = static_cast<std::size_t>(n) * n;
    AlignedBuffer<complex> a(nn), b(nn);
    auto* x = reinterpret_cast<typename W::complex*>(a.data());
    auto* y = reinterpret_cast<typename W::complex*>(b.data());
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    const unsigned flags = detail::begin_planning_locked<T>(opt);
    // forward: columns c0..c1 along y, out of place (input preserved), then all rows in place
    cols_fwd_ = W::plan_many(n, c1 - c0, x + c0, n, 1, y + c0, n, 1, FFTW_FORWARD, flags | FFTW_PRESERVE_INPUT);
    rows_fwd_ = W::plan_many(n, n, y, 1, n, y, 1, n, FFTW_FORWARD, flags);
    // backward: all columns in place, then rows r0..r1 in place
    cols_bwd_ = W::plan_many(n, n, y, n, 1, y, n, 1, FFTW_BACKWARD, flags);
    rows_bwd_ = W::plan_many(n, r1 - r0, y + static_cast<std::size_t>(r0) * n, 1, n,
                             y + static_cast<std::size_t>(r0) * n, 1, n, FFTW_BACKWARD, flags);
    if (!cols_fwd_ || !rows_fwd_ || !cols_bwd_ || !rows_bwd_) {
      destroy_locked();
      throw std::runtime_error("PrunedFft2: FFTW could not make a plan");
    }
    if (!opt.wisdom_file.empty()) W::export_wisdom(opt.wisdom_file.c_str());
    for (auto p : {cols_fwd_, rows_fwd_, cols_bwd_, rows_bwd_}) detail::describe<T>(p, description_);
  }
  PrunedFft2(const PrunedFft2&) = delete;
  PrunedFft2& operator=(const PrunedFft2&) = delete;
  ~PrunedFft2() {
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    destroy_locked();
  }

  const std::string& description() const noexcept { return description_; }
  bool may_allocate() const { return detail::may_allocate(description_, sizeof(T)); }

  /// out = F(in) for `in` zero outside the box (in is left unchanged).
  void forward(const complex* in, complex* out) const noexcept {
    auto* i = const_cast<typename W::complex*>(reinterpret_cast<const typename W::complex*>(in));
    auto* o = reinterpret_cast<typename W::complex*>(out);
    W::execute(cols_fwd_, i + c0_, o + c0_);
    for (int r = 0; r < n_; ++r) {  // the columns outside the box transform to zero
      complex* row = out + static_cast<std::size_t>(r) * n_;
      std::fill(row, row + c0_, complex(0));
      std::fill(row + c1_, row + n_, complex(0));
    }
    W::execute(rows_fwd_, o, o);
  }

  /// data = F^-1(data) (unnormalised), in place, right on the box's rows only.
  void backward_rows(complex* data) const noexcept {
    auto* d = reinterpret_cast<typename W::complex*>(data);
    W::execute(cols_bwd_, d, d);
    W::execute(rows_bwd_, d + static_cast<std::size_t>(r0_) * n_, d + static_cast<std::size_t>(r0_) * n_);
  }

 private:
  void destroy_locked() noexcept {
    for (auto* p : {&cols_fwd_, &rows_fwd_, &cols_bwd_, &rows_bwd_}) {
      if (*p) W::destroy(*p);
      *p = nullptr;
    }
  }
  int n_, r0_, r1_, c0_, c1_;
  std::string description_;
  typename W::plan cols_fwd_ = nullptr, rows_fwd_ = nullptr, cols_bwd_ = nullptr, rows_bwd_ = nullptr;
};

}  // namespace fwfs
