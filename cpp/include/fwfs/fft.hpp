// fwfs/fft.hpp -- FFTW plans and aligned buffers for the real-time core.
//
// Plan, then execute: an Fft2 makes its FFTW plans once, in its constructor, on a
// scratch buffer; forward()/backward() afterwards run the plan in place on any
// AlignedBuffer of the same size (FFTW's new-array execute), without allocating.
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

/// In-place 2-D complex FFT of n0 x n1 (rows x columns), planned once.
template <class T>
class Fft2 {
  using W = detail::fftw<T>;

 public:
  using complex = std::complex<T>;

  Fft2(int n0, int n1, const FftOptions& opt = {}) : n0_(n0), n1_(n1) {
    if (n0 < 1 || n1 < 1) throw std::invalid_argument("Fft2: sizes must be >= 1");
    if (opt.threads < 1) throw std::invalid_argument("Fft2: threads must be >= 1, got " + std::to_string(opt.threads));
    AlignedBuffer<complex> scratch(static_cast<std::size_t>(n0) * n1);
    auto* s = reinterpret_cast<typename W::complex*>(scratch.data());
    std::lock_guard<std::mutex> lock(detail::planner_mutex());
    if (!opt.wisdom_file.empty()) W::import_wisdom(opt.wisdom_file.c_str());  // a missing file is fine
    if (detail::threads_ready_locked<T>()) W::plan_with_nthreads(opt.threads);
    // Planning with MEASURE and above overwrites the scratch array; that is why plans
    // are made on a scratch buffer and not on the caller's data.
    // FFTW_NO_BUFFERING: buffered solvers allocate scratch on every execution, which a
    // real-time call must not do (seen with MEASURE plans in double precision).
    const unsigned flags = detail::planner_flags(opt.planner) | FFTW_NO_BUFFERING;
    fwd_ = W::plan_2d(n0, n1, s, s, FFTW_FORWARD, flags);
    bwd_ = W::plan_2d(n0, n1, s, s, FFTW_BACKWARD, flags);
    if (!fwd_ || !bwd_) {
      destroy_locked();
      throw std::runtime_error("Fft2: FFTW could not make a plan");
    }
    if (!opt.wisdom_file.empty()) W::export_wisdom(opt.wisdom_file.c_str());
    for (auto p : {fwd_, bwd_}) {
      char* text = W::sprint(p);
      if (text) {
        description_ += text;
        description_ += "\n";
        std::free(text);
      }
    }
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

  /// True when a plan uses an FFTW solver that may take heap memory at execution:
  /// buffered solvers with large buffers, the generic, Rader and Bluestein codelets of
  /// large prime factors, the TOMS 513 transpose. FFTW_NO_BUFFERING removes most of them;
  /// sizes with prime factors > 7, and some measured plans (e.g. double 128^2) keep one.
  /// Real-time code should pick N so that this is false (tests/cpp checks that every
  /// plan that allocated was flagged here).
  bool may_allocate() const {
    for (const char* solver : {"directbuf", "buffered", "generic", "rader", "bluestein", "toms513"})
      if (description_.find(solver) != std::string::npos) return true;
    return false;
  }

  /// Forward unnormalised DFT, in place. `data` must come from an AlignedBuffer.
  void forward(complex* data) const noexcept { run(fwd_, data); }
  /// Backward unnormalised DFT (no 1/N^2), in place.
  void backward(complex* data) const noexcept { run(bwd_, data); }

 private:
  void run(typename W::plan p, complex* data) const noexcept {
    auto* d = reinterpret_cast<typename W::complex*>(data);
    W::execute(p, d, d);
  }
  void destroy_locked() noexcept {
    if (fwd_) W::destroy(fwd_);
    if (bwd_) W::destroy(bwd_);
    fwd_ = nullptr;
    bwd_ = nullptr;
  }
  int n0_, n1_;
  std::string description_;
  typename W::plan fwd_ = nullptr;
  typename W::plan bwd_ = nullptr;
};

}  // namespace fwfs
