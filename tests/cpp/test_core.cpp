// C++ tests of the real-time core:
//  1. no heap allocation in set_phase / intensity / derivative / adjoint / slopes after
//     construction (every allocation function of the C library is interposed and
//     counted, so FFTW's and the STL's allocations are seen too);
//  2. one FFTW plan executed from several threads at once gives the serial result;
//  3. sensors planned concurrently from several threads (the planner lock) work.
// Prints one line per check and "N passed, M failed"; exit status 1 on any failure.
#include <fwfs/fwfs.hpp>

#include <Eigen/Dense>

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <limits>
#include <memory>
#include <type_traits>
#include <random>
#include <string>
#include <thread>
#include <utility>
#include <vector>

// The allocation counter interposes the C library's allocation functions, which the
// address and thread sanitizers interpose themselves: a build for them defines
// FWFS_TEST_NO_ALLOCATION_COUNTER, runs the same code and reports the counts as not
// measured (the count checks are then left to the plain and UBSan builds).
#ifndef FWFS_TEST_NO_ALLOCATION_COUNTER
constexpr bool kCounting = true;
extern "C" {
void* __libc_malloc(std::size_t);
void* __libc_calloc(std::size_t, std::size_t);
void* __libc_realloc(void*, std::size_t);
void* __libc_memalign(std::size_t, std::size_t);
void __libc_free(void*);
}

namespace {
std::atomic<long> g_allocations{0};
std::atomic<bool> g_counting{false};
inline void count() {
  if (g_counting.load(std::memory_order_relaxed)) g_allocations.fetch_add(1, std::memory_order_relaxed);
}
}  // namespace

extern "C" {
void* malloc(std::size_t n) {
  count();
  return __libc_malloc(n);
}
void* calloc(std::size_t a, std::size_t b) {
  count();
  return __libc_calloc(a, b);
}
void* realloc(void* p, std::size_t n) {
  count();
  return __libc_realloc(p, n);
}
void free(void* p) { __libc_free(p); }
void* memalign(std::size_t al, std::size_t n) {
  count();
  return __libc_memalign(al, n);
}
void* aligned_alloc(std::size_t al, std::size_t n) {
  count();
  return __libc_memalign(al, n);
}
int posix_memalign(void** p, std::size_t al, std::size_t n) {
  count();
  *p = __libc_memalign(al, n);
  return *p ? 0 : ENOMEM;
}
}
#else
constexpr bool kCounting = false;
namespace {
std::atomic<long> g_allocations{0};
std::atomic<bool> g_counting{false};
}  // namespace
#endif

namespace {

int g_passed = 0, g_failed = 0;
void check(bool ok, const char* what) {
  std::printf("%s: %s\n", ok ? "PASS" : "FAIL", what);
  (ok ? g_passed : g_failed)++;
}

// The allocations f makes (0 when the counter is not built in: the checks below then
// test everything but the count).
long allocations_during(const std::function<void()>& f) {
  g_allocations = 0;
  g_counting = true;
  f();
  g_counting = false;
  return g_allocations.load();
}

template <class T>
void no_allocation(const char* label, int threads, fwfs::Planner planner = fwfs::Planner::Estimate) {
  const int n = 64;
  const auto p64 = fwfs::disc_pupil(n, 16);
  std::vector<T> pupil(p64.begin(), p64.end());
  fwfs::FftOptions opt;
  opt.threads = threads;
  opt.planner = planner;
  // a modulated pyramid: several channels, the heaviest path
  const auto masks = fwfs::sample(fwfs::masks::pyramid(n, 12), n, 4.0, 8);
  fwfs::Sensor<T> s(n, pupil.data(), masks, nullptr, opt);
  const auto spec = fwfs::masks::pyramid(n, 12);
  fwfs::ImageGeometry<T> geo(n, pupil.data(), spec.images, spec.slope_x, spec.slope_y);
  std::vector<T> phi(n * n), h(n * n), out(n * n), sx(geo.rows() * geo.cols()), sy(sx.size());
  std::mt19937 rng(3);
  std::normal_distribution<double> g;
  for (int i = 0; i < n * n; ++i) phi[i] = T(0.3 * g(rng) * pupil[i]), h[i] = T(g(rng));
  s.intensity(phi.data(), out.data());  // warm-up outside the counted region
  const long count = allocations_during([&] {
    for (int k = 0; k < 50; ++k) {
      s.set_phase(phi.data());
      s.intensity(out.data());
      s.derivative(h.data(), out.data());
      s.adjoint(h.data(), out.data());
      s.adjoint(phi.data(), h.data(), out.data());
      s.intensity(phi.data(), out.data());
      geo.slopes(out.data(), sx.data(), sy.data());
    }
  });
  // a measured plan may legitimately pick a solver that allocates (see fft_sizes_allocation)
  std::printf("  %s, %d FFTW thread(s): %ld allocations in 50 x 7 calls%s\n", label, threads, count,
              s.fft_may_allocate() ? " (plan flagged may_allocate)" : "");
  check(count == 0 || s.fft_may_allocate(), label);
}

template <class T>
void nope_no_allocation() {
  const int n = 64;
  const auto p64 = fwfs::disc_pupil(n, 16);
  std::vector<T> pupil(p64.begin(), p64.end());
  fwfs::FftOptions opt;
  opt.planner = fwfs::Planner::Estimate;
  fwfs::Sensor<T> s(n, pupil.data(), fwfs::sample(fwfs::masks::pyramid(n, 16), n), nullptr, opt);
  fwfs::NopeOptions no;
  no.iterations = 5;
  no.warm_start = true;
  // a low/high band split, the variant with the most work per iteration
  std::vector<double> low(n * n), high(n * n);
  for (int y = 0; y < n; ++y)
    for (int x = 0; x < n; ++x) {
      const double k = std::hypot(fwfs::fft_frequency(y, n), fwfs::fft_frequency(x, n));
      low[y * n + x] = k < 8 ? 1.0 : 0.0;
      high[y * n + x] = 1.0 - low[y * n + x];
    }
  no.bands = {{low, 1.0}, {high, 0.5}};
  fwfs::Nope<fwfs::Sensor<T>> solver(s, no);
  std::vector<T> truth(n * n), frame(n * n), out(n * n), hist(5 * n * n);
  for (int i = 0; i < n * n; ++i) truth[i] = T(0.2 * std::sin(0.05 * i) * pupil[i]);
  s.intensity(truth.data(), frame.data());
  solver.reconstruct(frame.data(), nullptr, out.data());
  int iterations = 0;
  const long count = allocations_during([&] {
    for (int k = 0; k < 20; ++k) iterations += solver.reconstruct(frame.data(), nullptr, out.data(), hist.data()).iterations;
  });
  std::printf("  NOPE %s: %ld allocations in 20 calls (%d iterations)\n", sizeof(T) == 4 ? "float" : "double", count,
              iterations);
  check((count == 0 || s.fft_may_allocate()) && iterations == 100, "no allocation in Nope<Sensor>::reconstruct");
}

// NOPE (5 iterations) on a command-space model (unknowns: the mirror's commands, with the
// Laplacian prior centred on the start): one call to warm up, then the heap allocations
// counted over 20 calls from the same start, and the iterations they ran (100 expected).
template <class Model>
std::pair<long, int> command_nope_allocations(Model& model, int na, int nd) {
  using T = typename Model::Real;
  fwfs::NopeOptions no;
  no.iterations = 5;
  fwfs::Nope<Model> solver(model, no);
  std::vector<T> c0(na), truth(na), frame(nd), out(na);
  for (int a = 0; a < na; ++a) truth[a] = T(0.3 * std::sin(0.7 * a)), c0[a] = T(0.8) * truth[a];
  model.set_point(truth.data());
  model.frame(frame.data());
  model.set_prior_centre(c0.data());
  solver.reconstruct(frame.data(), c0.data(), out.data());
  int iterations = 0;
  const long count = allocations_during([&] {
    for (int k = 0; k < 20; ++k) {
      model.set_prior_centre(c0.data());
      iterations += solver.reconstruct(frame.data(), c0.data(), out.data()).iterations;
    }
  });
  return {count, iterations};
}

// NOPE on the command-space oversampled model (mirror commands as the unknowns, the
// optics on a 2x finer grid binned to the detector, with the Laplacian prior), as
// CommandModel and in its real-time form FineModel (fine_model.hpp)
template <class T, template <class> class Model = fwfs::CommandModel>
void command_nope_no_allocation() {
  const int n = 24, m = 2, d = 8;
  const auto fine64 = fwfs::disc_pupil(m * n, m * d);
  std::vector<T> fine(fine64.begin(), fine64.end());
  fwfs::FftOptions opt;
  opt.planner = fwfs::Planner::Estimate;
  fwfs::Sensor<T> s(m * n, fine.data(), fwfs::sample(fwfs::masks::pyramid(m * n, m * 6), m * n), nullptr, opt);
  fwfs::FriedDM<T> dm(d, m * n, fine.data());
  Model<T> model(dm, s, m, 0.3);
  const auto [count, iterations] = command_nope_allocations(model, dm.actuators(), n * n);
  std::printf("  command-space NOPE (%s) %s: %ld allocations in 20 calls (%d iterations)\n",
              std::is_same<Model<T>, fwfs::FineModel<T>>::value ? "FineModel" : "CommandModel",
              sizeof(T) == 4 ? "float" : "double", count, iterations);
  bool may_allocate = s.fft_may_allocate();
  if constexpr (std::is_same<Model<T>, fwfs::FineModel<T>>::value) {
    check(model.separable(), "FineModel: the pyramid's separable mask takes the 1-D passes");
    may_allocate = may_allocate || model.fft_may_allocate();
  }
  check((count == 0 || may_allocate) && iterations == 100, "no allocation in Nope<CommandModel>::reconstruct");
}

// NOPE on the sub-pixel phase model (subpixel_model.hpp): the optics on the detector
// grid, the mirror's phase at the 2 x 2 fine points of each pixel, the Laplacian prior
template <class T>
void subpixel_nope_no_allocation() {
  const int n = 24, m = 2, d = 8;
  const auto fine64 = fwfs::disc_pupil(m * n, m * d);
  const auto det64 = fwfs::disc_pupil(n, d);
  std::vector<T> fine(fine64.begin(), fine64.end()), det(det64.begin(), det64.end());
  fwfs::FftOptions opt;
  opt.planner = fwfs::Planner::Estimate;
  fwfs::Sensor<T> s(n, det.data(), fwfs::sample(fwfs::masks::pyramid(n, 6), n), nullptr, opt);
  fwfs::FriedDM<T> dm(d, m * n, fine.data());
  fwfs::SubpixelModel<T> model(dm, s, m, fine.data(), 0.3);
  check(model.separable(), "SubpixelModel: the pyramid's separable mask takes the 1-D passes");
  const auto [count, iterations] = command_nope_allocations(model, dm.actuators(), n * n);
  std::printf("  sub-pixel NOPE %s, separable passes: %ld allocations in 20 calls (%d iterations)\n",
              sizeof(T) == 4 ? "float" : "double", count, iterations);
  check((count == 0 || model.fft_may_allocate()) && iterations == 100,
        "no allocation in Nope<SubpixelModel>::reconstruct (separable passes)");
  // a 3-sided pyramid is not separable: the 2-D transforms
  fwfs::Sensor<T> s3(n, det.data(), fwfs::sample(fwfs::masks::three_sided_pyramid(n, 6), n), nullptr, opt);
  fwfs::SubpixelModel<T> model3(dm, s3, m, fine.data(), 0.3);
  check(!model3.separable(), "SubpixelModel: a 3-sided pyramid takes the 2-D transforms");
  const auto [count3, iterations3] = command_nope_allocations(model3, dm.actuators(), n * n);
  std::printf("  sub-pixel NOPE %s, 2-D transforms: %ld allocations in 20 calls (%d iterations)\n",
              sizeof(T) == 4 ? "float" : "double", count3, iterations3);
  check((count3 == 0 || model3.fft_may_allocate()) && iterations3 == 100,
        "no allocation in Nope<SubpixelModel>::reconstruct (2-D transforms)");
  bool refused = false;
  try {
    fwfs::SubpixelModel<T> bad(dm, s, 3, fine.data());
  } catch (const std::invalid_argument&) {
    refused = true;
  }
  check(refused, "SubpixelModel: a mirror not on m times the sensor's grid is refused");
}

// FFTW's solvers for some sizes (buffered, generic/Rader for large prime factors)
// take heap memory at execution. Measured plans depend on timings, so the sweep checks
// the detector instead: every plan that allocated must say may_allocate(); and estimated
// (deterministic) single-precision plans at FFT-friendly sizes must not allocate.
struct SweepResult {
  std::string allocating, missed, flagged;
};

template <class T>
SweepResult sweep(const std::vector<int>& sizes, int threads, fwfs::Planner planner) {
  SweepResult r;
  for (int n : sizes) {
    fwfs::FftOptions opt;
    opt.threads = threads;
    opt.planner = planner;
    fwfs::Fft2<T> fft(n, n, opt);
    // a pupil-like box, as the sensors prune to (docs/spec.md section 7)
    fwfs::PrunedFft2<T> pruned(n, n / 8, n - n / 8, n / 8 + 1, n - n / 8, opt);
    fwfs::AlignedBuffer<std::complex<T>> b(static_cast<std::size_t>(n) * n), c(b.size());
    fft.forward(b.data());
    // every transform the chosen plans execute: in place forward and backward, out of
    // place forward, the pruned forward and backward
    const long count = allocations_during([&] {
      for (int k = 0; k < 5; ++k) {
        fft.forward(b.data()), fft.backward(b.data());
        fft.forward(b.data(), c.data());
        pruned.forward(b.data(), c.data()), pruned.backward_rows(c.data());
      }
    });
    const bool flagged = fft.may_allocate() || pruned.may_allocate();
    if (count) r.allocating += " " + std::to_string(n) + "(" + std::to_string(count) + ")";
    if (count && !flagged) r.missed += " " + std::to_string(n);
    if (flagged) r.flagged += " " + std::to_string(n);
  }
  std::printf("  FFTW %s, %d thread(s), %s plans, sizes allocating in 5 x 5 executions:%s\n",
              sizeof(T) == 4 ? "float" : "double", threads, planner == fwfs::Planner::Estimate ? "estimated" : "measured",
              r.allocating.empty() ? " none" : r.allocating.c_str());
  return r;
}

void fft_sizes_allocation() {
  const std::vector<int> friendly = {48, 64, 96, 128, 160, 192, 256};
  const auto e1 = sweep<float>(friendly, 1, fwfs::Planner::Estimate);
  const auto e2 = sweep<float>(friendly, 2, fwfs::Planner::Estimate);
  check(e1.allocating.empty() && e2.allocating.empty(),
        "no allocation in estimated single-precision FFTW plans at FFT-friendly sizes");
  // The measured plans are chosen as the fastest of candidates that do not allocate
  // (fwfs/fft.hpp): at FFT-friendly sizes, the ELT's 160 and 128 included, they must
  // make no allocation at all, in both precisions, and not be flagged.
  const std::vector<int> rt = {96, 128, 160};
  const auto m1 = sweep<float>(rt, 1, fwfs::Planner::Measure), m2 = sweep<double>(rt, 1, fwfs::Planner::Measure);
  check(m1.allocating.empty() && m2.allocating.empty() && m1.flagged.empty() && m2.flagged.empty(),
        "no allocation in the chosen measured plans (float and double, N = 96, 128, 160, every transform)");
  std::string missed;
  for (const auto& r : {sweep<float>({74, 148}, 1, fwfs::Planner::Measure), sweep<float>({77, 111}, 1, fwfs::Planner::Estimate),
                        m1, m2, e1, e2})
    missed += r.missed;
  if (!missed.empty()) std::printf("  allocating plans not flagged by may_allocate():%s\n", missed.c_str());
  check(missed.empty(), "every FFTW plan that allocated is flagged by Fft2::may_allocate()");
}

void mirror_and_mvm_no_allocation() {
  const int n = 48;
  const auto p64 = fwfs::disc_pupil(n, 12);
  std::vector<float> pupil(p64.begin(), p64.end());
  fwfs::FriedDM<float> dm(12, n, pupil.data());
  const auto spec = fwfs::masks::pyramid(n, 12);
  fwfs::ImageGeometry<float> geo(n, pupil.data(), spec.images, spec.slope_x, spec.slope_y);
  fwfs::MVM<float> full(n, fwfs::SignalKind::FullFrame), slopes(n, fwfs::SignalKind::Slopes, &geo);
  const int na = dm.actuators();
  std::vector<float> c(na, 0.1f), phase(n * n), frame(n * n, 1.0f);
  std::vector<float> R1(static_cast<std::size_t>(na) * full.signal_length(), 1e-3f), ref1(full.signal_length());
  std::vector<float> R2(static_cast<std::size_t>(na) * slopes.signal_length(), 1e-3f), ref2(slopes.signal_length());
  full.set_reconstructor(R1.data(), na, ref1.data());
  slopes.set_reconstructor(R2.data(), na, ref2.data());
  dm.fit(phase.data(), c.data());
  std::vector<int> valid(12 * 12);
  for (int i = 0; i < 12; ++i)
    for (int j = 0; j < 12; ++j) valid[i * 12 + j] = pupil[(i + 18) * n + (j + 18)] > 0;
  fwfs::PCuReD<float> pcured(12, valid, dm.active(), {-0.2, 1.0, -0.2}, {-0.2, 1.0, -0.2}, 2);
  fwfs::PCuReD<float> rows(12, valid, dm.active(), {1.0}, {1.0}, 2);
  {
    std::vector<double> w(12 * 12 * 2 * 3 * 12, 1e-2);
    rows.set_row_operators(1, w.data(), w.data());
  }
  std::vector<float> sx(144, 0.01f), sy(144, -0.02f);
  bool ok = true;
  const long count = allocations_during([&] {
    for (int k = 0; k < 20; ++k) {
      dm.phase(c.data(), phase.data());
      dm.fit(phase.data(), c.data());
      dm.phase_adjoint(phase.data(), c.data());
      ok = ok && full.reconstruct(frame.data(), c.data()) == fwfs::MvmStatus::Ok &&
           slopes.reconstruct(frame.data(), c.data()) == fwfs::MvmStatus::Ok;
      ok = ok && pcured.reconstruct(sx.data(), sy.data(), c.data()) == fwfs::PCuReDStatus::Ok;
      ok = ok && rows.reconstruct(sx.data(), sy.data(), c.data()) == fwfs::PCuReDStatus::Ok;
    }
  });
  std::printf("  mirror phase/fit, MVM and PCuReD reconstruct (%d actuators): %ld allocations in 20 x 5 calls\n",
              na, count);
  check(count == 0 && ok,
        "no allocation in FriedDM::phase/fit/phase_adjoint, MVM::reconstruct and PCuReD::reconstruct (taps and row-global)");
}

// MVM and PCuReD refuse a non-finite input, a frame without flux and a result that does not
// fit T with a status (noexcept), leaving the commands untouched; a good input is Ok.
void mvm_and_pcured_statuses() {
  const int n = 48;
  const auto p64 = fwfs::disc_pupil(n, 12);
  std::vector<float> pupil(p64.begin(), p64.end());
  fwfs::FriedDM<float> dm(12, n, pupil.data());
  const int na = dm.actuators();
  fwfs::MVM<float> mvm(n, fwfs::SignalKind::FullFrame);
  std::vector<float> frame(n * n, 1.0f), c(na, 5.0f);
  check(mvm.reconstruct(frame.data(), c.data()) == fwfs::MvmStatus::NotCalibrated && c[0] == 5.0f,
        "MVM: not calibrated -> not_calibrated, commands untouched");
  std::vector<float> R(static_cast<std::size_t>(na) * mvm.signal_length(), 1e-3f), ref(mvm.signal_length());
  mvm.set_reconstructor(R.data(), na, ref.data());
  auto untouched = [&] { return std::all_of(c.begin(), c.end(), [](float v) { return v == 5.0f; }); };
  frame[77] = std::numeric_limits<float>::quiet_NaN();
  check(mvm.reconstruct(frame.data(), c.data()) == fwfs::MvmStatus::NonFiniteFrame && untouched(),
        "MVM: a NaN pixel -> non_finite_frame, commands untouched");
  frame[77] = std::numeric_limits<float>::infinity();
  check(mvm.reconstruct(frame.data(), c.data()) == fwfs::MvmStatus::NonFiniteFrame && untouched(),
        "MVM: an inf pixel -> non_finite_frame, commands untouched");
  std::fill(frame.begin(), frame.end(), 0.0f);
  check(mvm.reconstruct(frame.data(), c.data()) == fwfs::MvmStatus::NoFlux && untouched(),
        "MVM: a dark frame -> no_flux, commands untouched");
  // a frame of total 1 with +-3e38 pixels: finite signal, R s overflows float
  frame[0] = 3e38f, frame[1] = -3e38f, frame[2] = 1.0f;
  std::fill(R.begin(), R.end(), 1e3f);
  mvm.set_reconstructor(R.data(), na, ref.data());
  check(mvm.reconstruct(frame.data(), c.data()) == fwfs::MvmStatus::NonFiniteResult && untouched(),
        "MVM: an overflowing product -> non_finite_result, commands untouched");
  std::fill(frame.begin(), frame.end(), 1.0f);
  check(mvm.reconstruct(frame.data(), c.data()) == fwfs::MvmStatus::Ok && !untouched(), "MVM: a good frame -> ok");

  std::vector<int> valid(12 * 12);
  for (int i = 0; i < 12; ++i)
    for (int j = 0; j < 12; ++j) valid[i * 12 + j] = pupil[(i + 18) * n + (j + 18)] > 0;
  fwfs::PCuReD<float> pcured(12, valid, dm.active(), {-0.2, 1.0, -0.2}, {-0.2, 1.0, -0.2}, 2);
  std::vector<float> sx(144, 0.01f), sy(144, -0.02f);
  std::fill(c.begin(), c.end(), 5.0f);
  const int inside = static_cast<int>(std::find(valid.begin(), valid.end(), 1) - valid.begin());
  sx[inside] = std::numeric_limits<float>::quiet_NaN();
  check(pcured.reconstruct(sx.data(), sy.data(), c.data()) == fwfs::PCuReDStatus::NonFiniteSlopes && untouched(),
        "PCuReD: a NaN slope -> non_finite_slopes, commands untouched");
  sx[inside] = 0.01f, sy[inside] = -std::numeric_limits<float>::infinity();
  check(pcured.reconstruct(sx.data(), sy.data(), c.data()) == fwfs::PCuReDStatus::NonFiniteSlopes && untouched(),
        "PCuReD: an inf slope -> non_finite_slopes, commands untouched");
  sy[inside] = -0.02f;
  std::vector<float> big(144, 3e38f);   // finite slopes whose sums go beyond float
  check(pcured.reconstruct(big.data(), big.data(), c.data()) == fwfs::PCuReDStatus::NonFiniteResult && untouched(),
        "PCuReD: commands beyond float -> non_finite_result, commands untouched");
  sx[0] = std::numeric_limits<float>::quiet_NaN();   // outside the pupil: never read
  check(valid[0] == 0 && pcured.reconstruct(sx.data(), sy.data(), c.data()) == fwfs::PCuReDStatus::Ok && !untouched(),
        "PCuReD: NaN off the valid subapertures is not read -> ok");
  // the row-global preprocessing keeps the statuses; a bad operator is refused, unchanged
  fwfs::PCuReD<float> rows(12, valid, dm.active(), {1.0}, {1.0}, 1);
  std::vector<double> w(12 * 12 * 2 * 1 * 12, 0.1);
  rows.set_row_operators(0, w.data(), w.data());
  std::fill(c.begin(), c.end(), 5.0f);
  sx[inside] = std::numeric_limits<float>::quiet_NaN();
  check(rows.reconstruct(sx.data(), sy.data(), c.data()) == fwfs::PCuReDStatus::NonFiniteSlopes && untouched(),
        "PCuReD row-global: a NaN slope -> non_finite_slopes, commands untouched");
  check(rows.reconstruct(big.data(), big.data(), c.data()) == fwfs::PCuReDStatus::NonFiniteResult && untouched(),
        "PCuReD row-global: commands beyond float -> non_finite_result, commands untouched");
  bool refused = false;
  w[static_cast<std::size_t>(inside) * 24 + 12 + inside % 12] = std::numeric_limits<double>::quiet_NaN();
  try {
    rows.set_row_operators(0, w.data(), w.data());
  } catch (const std::invalid_argument&) {
    refused = true;
  }
  try {
    rows.set_row_operators(12, w.data(), w.data());
    refused = false;
  } catch (const std::invalid_argument&) {
  }
  check(refused && rows.row_width() == 0, "PCuReD row-global: a non-finite coefficient or a width >= n is refused");
}

// PCuReD's replayed schedule (fwfs/pcured.hpp) against its reference algorithm: the
// replay makes the same floating-point operations in the same order, so the commands
// must be equal bit for bit, on pupils with a central obstruction and a spider-like gap
// (broken lines, many segments), 1 to 4 domains per axis, taps of 1, 3 and 9, in float
// and double. A replay that skipped or reordered a single step would differ.
template <class T>
bool pcured_replay_case(int n, double obstruction, int domains, int taps, unsigned seed, int row_width = -1) {
  std::vector<int> valid(static_cast<std::size_t>(n) * n);
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < n; ++j) {
      const double y = i + 0.5 - n / 2.0, x = j + 0.5 - n / 2.0, r = std::hypot(x, y) / (n / 2.0);
      valid[i * n + j] = r <= 1.0 && r >= obstruction && std::abs(x) > 0.6;  // a vertical spider
    }
  std::vector<int> active;  // every corner of a valid subaperture
  for (int i = 0; i <= n; ++i)
    for (int j = 0; j <= n; ++j) {
      bool a = false;
      for (int di : {-1, 0})
        for (int dj : {-1, 0}) {
          const int si = i + di, sj = j + dj;
          a = a || (si >= 0 && sj >= 0 && si < n && sj < n && valid[si * n + sj]);
        }
      if (a) active.push_back(i * (n + 1) + j);
    }
  std::vector<double> h(static_cast<std::size_t>(taps));
  for (int t = 0; t < taps; ++t) h[t] = t == taps / 2 ? 1.0 : -0.3 / (1 + std::abs(t - taps / 2));
  fwfs::PCuReD<T> pc(n, valid, active, h, h, domains);
  std::mt19937 rng(seed);
  std::normal_distribution<double> g;
  if (row_width >= 0) {  // random dense row operators (every coefficient read or skipped by the geometry)
    std::vector<double> wx(static_cast<std::size_t>(n) * n * 2 * (2 * row_width + 1) * n), wy(wx.size());
    for (auto& v : wx) v = g(rng);
    for (auto& v : wy) v = g(rng);
    pc.set_row_operators(row_width, wx.data(), wy.data());
  }
  std::vector<T> sx(valid.size()), sy(valid.size()), a(active.size()), b(active.size());
  for (std::size_t i = 0; i < valid.size(); ++i) sx[i] = T(g(rng)), sy[i] = T(g(rng));
  pc.reconstruct(sx.data(), sy.data(), a.data());
  pc.reconstruct_reference(sx.data(), sy.data(), b.data());
  bool same = true;
  for (std::size_t i = 0; i < a.size(); ++i) same = same && a[i] == b[i];
  // split over a pool of 2 (preprocessing rows or chords, every domain's passes on the
  // two threads), then the same pool run serially: the same bits as the reference
  static fwfs::Pool pool(2);
  pc.set_pool(&pool);
  for (bool serial : {false, true}) {
    pool.set_serial(serial);
    std::fill(a.begin(), a.end(), T(0));
    same = same && pc.reconstruct(sx.data(), sy.data(), a.data()) == fwfs::PCuReDStatus::Ok;
    for (std::size_t i = 0; i < a.size(); ++i) same = same && a[i] == b[i];
  }
  pool.set_serial(false);
  pc.set_pool(nullptr);
  return same;
}

void pcured_replay_equals_reference() {
  bool ok = true;
  int cases = 0;
  for (int n : {8, 17, 40})
    for (double obstruction : {0.0, 0.3})
      for (int domains : {1, 2, 3, 4})
        for (int taps : {1, 3, 9}) {
          if (domains > n / 2) continue;
          ok = ok && pcured_replay_case<float>(n, obstruction, domains, taps, 7u + cases) &&
               pcured_replay_case<double>(n, obstruction, domains, taps, 11u + cases);
          ++cases;
        }
  std::printf("  %d geometries x 2 precisions\n", cases);
  check(ok, "PCuReD's replayed schedule equals its reference algorithm bit for bit (1 thread, a pool of 2, the "
            "pool serial)");
  // the row-global preprocessing: packed chords against the dense operators
  int row_cases = 0;
  bool row_ok = true;
  for (int n : {8, 17, 40})
    for (double obstruction : {0.0, 0.3})
      for (int w : {0, 1, 2}) {
        row_ok = row_ok && pcured_replay_case<float>(n, obstruction, 2, 1, 101u + row_cases, w) &&
                 pcured_replay_case<double>(n, obstruction, 1, 1, 131u + row_cases, w);
        ++row_cases;
      }
  std::printf("  row-global: %d geometries x widths x 2 precisions\n", row_cases);
  check(row_ok, "PCuReD's row-global preprocessing (packed chords) equals its dense definition bit for bit (1 thread, "
                "a pool of 2, the pool serial)");
}

// A pipeline on a 48 x 48 pyramid (12 subapertures): PCuReD-free calibration with a
// random reconstructor (the allocation and swap checks do not need an accurate one)
template <class T>
fwfs::Calibration<T> small_calibration(fwfs::SeedKind seed, unsigned rng_seed, int iterations = 2) {
  const int n = 48, d = 12;
  fwfs::Calibration<T> cal;
  cal.n = n;
  cal.pupil = fwfs::disc_pupil(n, d);
  cal.masks = fwfs::sample(fwfs::masks::pyramid(n, 12), n);
  cal.fft.planner = fwfs::Planner::Estimate;
  cal.subapertures = d;
  cal.seed = seed;
  cal.bad_pixels.assign(static_cast<std::size_t>(n) * n, 0);
  cal.bad_pixels[static_cast<std::size_t>(18) * n + 20] = 1;  // a dead pixel in an image
  cal.options.iterations = iterations;
  cal.options.saturation = 50.0;
  cal.options.max_saturated = 0.01;
  cal.options.clip = 2.0;
  std::vector<float> pf(cal.pupil.begin(), cal.pupil.end());
  fwfs::FriedDM<float> dm(d, n, pf.data());
  fwfs::ImageGeometry<float> geo(n, pf.data(), cal.masks.images, cal.masks.slope_x, cal.masks.slope_y);
  const std::size_t len = seed == fwfs::SeedKind::MvmSlopes ? 2 * geo.pupil_pixels() : static_cast<std::size_t>(n) * n;
  std::mt19937 rng(rng_seed);
  std::normal_distribution<double> g;
  cal.R.resize(static_cast<std::size_t>(dm.actuators()) * len);
  for (auto& v : cal.R) v = T(1e-2 * g(rng));
  cal.reference.assign(len, T(0));
  return cal;
}

template <class T>
void pipeline_no_allocation() {
  auto cal = small_calibration<T>(fwfs::SeedKind::MvmFullFrame, 1);
  fwfs::Pipeline<T> p(cal);
  const std::size_t nn = p.frame_size();
  std::vector<T> frame(nn), bad(nn), cmd(static_cast<std::size_t>(p.actuators()));
  std::vector<T> zero(nn, T(0));
  const auto& sensor = p.stages().sensor();
  std::vector<T> phi(nn);
  for (std::size_t i = 0; i < nn; ++i) phi[i] = T(0.2 * std::sin(0.03 * double(i)));
  const_cast<fwfs::Sensor<T>&>(sensor).intensity(phi.data(), frame.data());  // a frame of the model
  bad = frame;
  bad[100] = std::numeric_limits<T>::quiet_NaN();
  p.process(frame.data(), cmd.data());
  auto next = std::make_unique<fwfs::PipelineStages<T>>(small_calibration<T>(fwfs::SeedKind::MvmFullFrame, 2));
  int ok = 0, refused = 0;
  const long count = allocations_during([&] {
    for (int k = 0; k < 30; ++k) {
      const auto s = p.process((k % 5 == 4 ? bad : (k % 7 == 6 ? zero : frame)).data(), cmd.data());
      (fwfs::refused(s) ? refused : ok)++;
    }
  });
  p.offer(std::move(next));  // outside the count: offering runs on the configuring thread
  const long swap = allocations_during([&] { p.process(frame.data(), cmd.data()); });
  bool finite = true;
  for (T v : cmd) finite = finite && std::isfinite(v);
  std::printf("  pipeline %s: %ld allocations in 30 frames (%d ok, %d refused), %ld in the frame that swapped\n",
              sizeof(T) == 4 ? "float" : "double", count, ok, refused, swap);
  check(count == 0 && swap == 0 && refused == 10 && ok == 20 && finite && p.collect() == 1,
        "no allocation in Pipeline::process, refused frames and a calibration swap included");
}

// A loop thread processes frames while another thread offers new calibrations: every
// frame is processed with one complete calibration, nothing is lost or freed early
void pipeline_swap_from_another_thread() {
  fwfs::Pipeline<float> p(small_calibration<float>(fwfs::SeedKind::MvmSlopes, 3, 1));
  const std::size_t nn = p.frame_size();
  std::vector<float> frame(nn), cmd(static_cast<std::size_t>(p.actuators()));
  std::vector<float> zero(nn, 0.f);
  const_cast<fwfs::Sensor<float>&>(p.stages().sensor()).intensity(zero.data(), frame.data());
  std::atomic<bool> done{false};
  std::atomic<int> offered{0}, collected{0};
  std::thread configure([&] {
    for (unsigned k = 0; k < 8; ++k) {
      auto next = std::make_unique<fwfs::PipelineStages<float>>(small_calibration<float>(fwfs::SeedKind::MvmSlopes, 10 + k, 1));
      while (p.pending()) std::this_thread::yield();  // the loop took the last one
      collected += p.collect();                       // free what it retired, off the loop
      offered += p.offer(std::move(next)) ? 1 : 0;
    }
    while (p.pending()) std::this_thread::yield();
    collected += p.collect();
    done = true;
  });
  int frames = 0, bad = 0;
  while (!done.load() || frames < 50) {
    const auto s = p.process(frame.data(), cmd.data());
    ++frames;
    bad += fwfs::refused(s) ? 1 : 0;
    for (float v : cmd) bad += std::isfinite(v) ? 0 : 1;
  }
  configure.join();
  collected += p.collect();
  std::printf("  %d frames while 8 calibrations were offered (%d taken and freed off the loop thread)\n", frames,
              collected.load());
  check(bad == 0 && offered == 8 && collected == 8, "calibrations swapped from another thread while frames are processed");
}

// A loop thread processes frames while a reader thread drains the telemetry ring: every
// record is read once, in frame order, with the status and commands the loop returned,
// and records read + dropped = frames
void telemetry_drained_from_another_thread() {
  auto cal = small_calibration<float>(fwfs::SeedKind::MvmSlopes, 5, 1);
  cal.options.telemetry = 16;
  fwfs::Pipeline<float> p(cal);
  const std::size_t nn = p.frame_size(), na = static_cast<std::size_t>(p.actuators());
  std::vector<float> frame(nn), zero(nn, 0.f);
  const_cast<fwfs::Sensor<float>&>(p.stages().sensor()).intensity(zero.data(), frame.data());
  const int frames = 400;
  std::vector<std::vector<float>> sent(frames, std::vector<float>(na));
  std::vector<int> statuses(frames);
  // what the reader saw, compared with what the loop returned once both are done
  std::vector<fwfs::TelemetryRecord> got;
  std::vector<std::vector<float>> got_commands;
  got.reserve(frames), got_commands.reserve(frames);
  std::atomic<bool> done{false};
  std::thread reader([&] {
    fwfs::TelemetryRecord r;
    std::vector<float> c(na);
    for (;;) {
      const bool finished = done.load(std::memory_order_acquire);
      while (p.telemetry().pop(r, c.data(), nullptr)) got.push_back(r), got_commands.push_back(c);
      if (finished) break;
      std::this_thread::yield();
    }
  });
  for (int k = 0; k < frames; ++k) {
    std::vector<float> f = frame;
    if (k % 9 == 4) f[nn / 2 + 5] = std::numeric_limits<float>::quiet_NaN();  // refused frames too
    f[(static_cast<std::size_t>(k) * 7) % nn] *= 1.5f;
    statuses[k] = static_cast<int>(p.process(f.data(), sent[k].data()));
  }
  done.store(true, std::memory_order_release);
  reader.join();
  long wrong = 0;
  for (std::size_t i = 0; i < got.size(); ++i) {
    const auto k = static_cast<std::size_t>(got[i].frame);
    wrong += (k >= static_cast<std::size_t>(frames) || (i && got[i].frame <= got[i - 1].frame) ||
              got[i].status != statuses[k] || got_commands[i] != sent[k]) ? 1 : 0;
  }
  const long read = static_cast<long>(got.size()), dropped = static_cast<long>(p.telemetry().dropped());
  std::printf("  %d frames: %ld records drained by another thread, %ld dropped\n", frames, read, dropped);
  check(wrong == 0 && read + dropped == frames && read > 0,
        "telemetry drained from another thread: every record once, in order, as the loop wrote it");
}

void counter_sees_allocations() {
  if (!kCounting) {
    std::printf("  allocation counting off (FWFS_TEST_NO_ALLOCATION_COUNTER): counts are not measured\n");
    return;
  }
  const long count = allocations_during([] {
    std::vector<double> v(1000, 1.0);
    void* volatile p = fwfs::detail::fftw<float>::malloc(64);
    fwfs::detail::fftw<float>::free(p);
    (void)v;
  });
  check(count >= 2, "the allocation counter sees operator new and fftw_malloc");
}

// 20 normalised forward + backward round trips, in place
void round_trips(const fwfs::Fft2<float>& fft, fwfs::AlignedBuffer<std::complex<float>>& b, int n) {
  for (int k = 0; k < 20; ++k) {
    fft.forward(b.data());
    fft.backward(b.data());
    for (int i = 0; i < n * n; ++i) b[i] *= 1.0f / float(n * n);
  }
}

// The plans the measuring planner chooses (FFTW's, row and column passes, stack-buffered
// chunks) compute the same transforms as FFTW's estimated 2-D plan: forward, backward,
// out of place, and the pruned pair on a box-supported field. Both are FFTs of the same
// data, so they differ by rounding only: a few eps per butterfly level, log2(N^2)
// levels; the bound 8 eps log2(N^2) max|X| is several times the expected max error
// (random errors grow as sqrt of the levels) and far below any indexing or stride
// mistake, which moves O(max|X|).
template <class T>
void chosen_plans_agree() {
  using C = std::complex<T>;
  bool ok = true;
  double worst = 0;
  for (int n : {74, 128, 160}) {
    fwfs::FftOptions measured, estimated;
    estimated.planner = fwfs::Planner::Estimate;
    fwfs::Fft2<T> fm(n, n, measured), fe(n, n, estimated);
    const int r0 = n / 8, r1 = n - n / 8, c0 = n / 8 + 1, c1 = n - n / 8;
    fwfs::PrunedFft2<T> pm(n, r0, r1, c0, c1, measured);
    const std::size_t nn = static_cast<std::size_t>(n) * n;
    fwfs::AlignedBuffer<C> x(nn), a(nn), b(nn), c(nn);
    std::mt19937 rng(n);
    std::normal_distribution<double> g;
    for (int y = 0; y < n; ++y)
      for (int xx = 0; xx < n; ++xx)
        x[y * n + xx] = (y >= r0 && y < r1 && xx >= c0 && xx < c1) ? C(T(g(rng)), T(g(rng))) : C(0);
    const std::vector<C> x0(x.data(), x.data() + nn);
    auto compare = [&](const C* u, const C* v, int row_from, int row_to) {
      double err = 0, big = 0;
      for (int y = row_from; y < row_to; ++y)
        for (int xx = 0; xx < n; ++xx) {
          err = std::max(err, static_cast<double>(std::abs(u[y * n + xx] - v[y * n + xx])));
          big = std::max(big, static_cast<double>(std::abs(v[y * n + xx])));
        }
      const double bound = 8 * std::numeric_limits<T>::epsilon() * std::log2(double(nn)) * big;
      worst = std::max(worst, err / bound);
      ok = ok && err <= bound;
    };
    for (std::size_t i = 0; i < nn; ++i) a[i] = x[i], b[i] = x[i];
    fm.forward(a.data()), fe.forward(b.data());
    compare(a.data(), b.data(), 0, n);
    fm.forward(x.data(), c.data());  // out of place, x kept
    compare(c.data(), b.data(), 0, n);
    pm.forward(x.data(), c.data());
    compare(c.data(), b.data(), 0, n);
    // the fused products out = m . F(x) (each plan's last pass, stack-buffered or not,
    // and FFTW's 2-D plan of the estimated planner) against F(x) times m afterwards:
    // the product adds one rounding of |m| |F(x)| to the transform's error
    fwfs::AlignedBuffer<C> m(nn), ref(nn);
    for (std::size_t i = 0; i < nn; ++i) m[i] = C(T(g(rng)), T(g(rng))), ref[i] = m[i] * b[i];
    for (std::size_t i = 0; i < nn; ++i) a[i] = x[i];
    fm.forward_times(a.data(), m.data());
    compare(a.data(), ref.data(), 0, n);
    for (std::size_t i = 0; i < nn; ++i) a[i] = x[i];
    fe.forward_times(a.data(), m.data());
    compare(a.data(), ref.data(), 0, n);
    fm.forward_times(x.data(), c.data(), m.data());
    compare(c.data(), ref.data(), 0, n);
    fe.forward_times(x.data(), c.data(), m.data());
    compare(c.data(), ref.data(), 0, n);
    pm.forward(x.data(), c.data(), m.data());
    compare(c.data(), ref.data(), 0, n);
    for (std::size_t i = 0; i < nn; ++i) a[i] = b[i], c[i] = b[i];
    fm.backward(a.data()), fe.backward(b.data());
    compare(a.data(), b.data(), 0, n);
    pm.backward_rows(c.data());
    compare(c.data(), b.data(), r0, r1);
    ok = ok && std::equal(x.data(), x.data() + nn, x0.begin());  // out-of-place transforms kept their input
  }
  std::printf("  %s: largest error of the chosen plans / bound %.3f\n", sizeof(T) == 4 ? "float" : "double", worst);
  check(ok, sizeof(T) == 4 ? "chosen measured plans (and their fused products) equal FFTW's estimated 2-D plan, float"
                           : "chosen measured plans (and their fused products) equal FFTW's estimated 2-D plan, double");
}

void shared_plan_from_threads() {
  // N = 160, measured: the chosen plans include stack-buffered passes (fwfs/fft.hpp),
  // whose buffer is on each calling thread's stack
  const int n = 160, jobs = 4;
  fwfs::Fft2<float> fft(n, n, {});
  std::vector<fwfs::AlignedBuffer<std::complex<float>>> bufs;
  for (int j = 0; j < jobs; ++j) {
    bufs.emplace_back(n * n);
    for (int i = 0; i < n * n; ++i) bufs[j][i] = std::complex<float>(std::sin(0.01f * i * (j + 1)), std::cos(0.02f * i));
  }
  // serial reference
  std::vector<std::vector<std::complex<float>>> ref(jobs);
  for (int j = 0; j < jobs; ++j) {
    fwfs::AlignedBuffer<std::complex<float>> b(n * n);
    for (int i = 0; i < n * n; ++i) b[i] = bufs[j][i];
    round_trips(fft, b, n);
    ref[j].assign(b.data(), b.data() + n * n);
  }
  std::vector<std::thread> pool;
  for (int j = 0; j < jobs; ++j)
    pool.emplace_back([&, j] {
      round_trips(fft, bufs[j], n);
    });
  for (auto& t : pool) t.join();
  bool same = true;
  for (int j = 0; j < jobs; ++j)
    for (int i = 0; i < n * n; ++i) same = same && bufs[j][i] == ref[j][i];
  check(same, "one FFTW plan executed from 4 threads equals the serial result bit for bit");
}

void concurrent_planning() {
  const int n = 48, jobs = 4;
  const auto p64 = fwfs::disc_pupil(n, 12);
  std::vector<double> phi(n * n);
  for (int i = 0; i < n * n; ++i) phi[i] = 0.2 * std::sin(0.37 * i) * p64[i];
  std::vector<std::vector<double>> frames(jobs, std::vector<double>(n * n));
  std::vector<std::thread> pool;
  for (int j = 0; j < jobs; ++j)
    pool.emplace_back([&, j] {
      fwfs::FftOptions opt;
      opt.planner = fwfs::Planner::Measure;
      fwfs::Sensor<double> s(n, p64.data(), fwfs::sample(fwfs::masks::cone(n, 12), n), nullptr, opt);
      s.intensity(phi.data(), frames[j].data());
    });
  for (auto& t : pool) t.join();
  double worst = 0, flux = 0, chi2 = 0;
  for (int i = 0; i < n * n; ++i) {
    for (int j = 1; j < jobs; ++j) worst = std::max(worst, std::abs(frames[j][i] - frames[0][i]));
    flux += frames[0][i], chi2 += p64[i];
  }
  check(worst < 1e-12 && std::abs(flux - chi2) < 1e-9 * chi2,
        "4 sensors planned concurrently (planner lock) agree and conserve flux");
}

}  // namespace

// Which sanitizers the build has (the pytest drivers check that the run they ask for is
// the one they get)

// ---- the worker pool (fwfs/pool.hpp) ---------------------------------------------------

// Every item of [0, n) is given once, to the share Pool::share_range names, whole blocks
// of grain per share, over many dispatches (the workers' epoch hand-over), threaded and
// serial; no allocation on dispatch.
void pool_splits_and_dispatches() {
  bool ok = true;
  for (int threads : {1, 2, 3}) {
    fwfs::Pool pool(threads);
    std::atomic<bool> good{true};  // written by the workers too
    for (bool serial : {false, true}) {
      pool.set_serial(serial);
      for (std::size_t n : {0u, 1u, 7u, 1000u, 25600u})
        for (std::size_t grain : {1u, 8u, 1024u}) {
          std::vector<int> owner(n, -1);
          std::atomic<int> calls{0};
          auto f = [&](std::size_t b, std::size_t e, int s) {
            ++calls;
            std::size_t rb, re;
            fwfs::Pool::share_range(n, grain, threads, s, rb, re);
            if (!(b == rb && e == re && b % grain == 0)) good = false;
            for (std::size_t i = b; i < e; ++i) owner[i] = owner[i] == -1 ? s : -2;
          };
          pool.for_each(n, grain, f);
          for (std::size_t i = 0; i < n; ++i) ok = ok && owner[i] >= 0;
          ok = ok && calls.load() <= threads;
        }
    }
    ok = ok && good.load();
    pool.set_serial(false);
    std::atomic<long> sum{0};
    auto add = [&](std::size_t b, std::size_t e, int) {
      long t = 0;
      for (std::size_t i = b; i < e; ++i) t += static_cast<long>(i);
      sum += t;
    };
    const long count = allocations_during([&] {
      for (int k = 0; k < 2000; ++k) pool.for_each(100, 1, add);
    });
    ok = ok && sum.load() == 2000L * 4950L && count == 0;
  }
  bool refused = false;
  try {
    fwfs::Pool bad(2, {0, 1});
  } catch (const std::invalid_argument& e) {
    refused = std::string(e.what()).find("pin") == 0;
  }
  check(ok && refused, "pool: every item once to its share, 2000 dispatches without allocation, a bad pin refused");
}

// The transforms split over a pool of 2: the same bits threaded and serial (same plans,
// same split), and equal to FFTW's estimated 2-D plan to rounding (the bound of
// chosen_plans_agree: both are FFTs of the same data, 8 eps log2(N^2) max|X|).
template <class T>
void pool_transforms_agree() {
  using C = std::complex<T>;
  bool same = true, close = true;
  fwfs::Pool pool(2);
  for (int n : {74, 160}) {
    for (fwfs::Planner planner : {fwfs::Planner::Estimate, fwfs::Planner::Measure}) {
      fwfs::FftOptions opt, est;
      opt.planner = planner;
      est.planner = fwfs::Planner::Estimate;
      fwfs::Fft2<T> fp(n, n, opt, &pool), fe(n, n, est);
      const int r0 = n / 8, r1 = n - n / 8, c0 = n / 8 + 1, c1 = n - n / 8;
      fwfs::PrunedFft2<T> pp(n, r0, r1, c0, c1, opt, &pool);
      const std::size_t nn = static_cast<std::size_t>(n) * n;
      fwfs::AlignedBuffer<C> x(nn), m(nn), ref(nn);
      std::mt19937 rng(n);
      std::normal_distribution<double> g;
      for (int y = 0; y < n; ++y)
        for (int xx = 0; xx < n; ++xx)
          x[y * n + xx] = (y >= r0 && y < r1 && xx >= c0 && xx < c1) ? C(T(g(rng)), T(g(rng))) : C(0);
      for (std::size_t i = 0; i < nn; ++i) m[i] = C(T(g(rng)), T(g(rng)));
      // each operation's result, threaded then serial
      auto run = [&](int op, fwfs::AlignedBuffer<C>& out) {
        for (std::size_t i = 0; i < nn; ++i) out[i] = x[i];
        switch (op) {
          case 0: fp.forward(out.data()); break;
          case 1: fp.backward(out.data()); break;
          case 2: fp.forward_times(out.data(), m.data()); break;
          case 3: fp.forward(x.data(), out.data()); break;
          case 4: fp.forward_times(x.data(), out.data(), m.data()); break;
          case 5: pp.forward(x.data(), out.data()); break;
          case 6: pp.forward(x.data(), out.data(), m.data()); break;
          default: pp.backward_rows(out.data()); break;
        }
      };
      for (int op = 0; op < 8; ++op) {
        fwfs::AlignedBuffer<C> a(nn), b(nn);
        pool.set_serial(false);
        run(op, a);
        pool.set_serial(true);
        run(op, b);
        pool.set_serial(false);
        same = same && std::memcmp(a.data(), b.data(), nn * sizeof(C)) == 0;
        // the reference: FFTW's estimated 2-D plan, the product after it
        for (std::size_t i = 0; i < nn; ++i) ref[i] = x[i];
        if (op == 1 || op == 7)
          fe.backward(ref.data());
        else
          fe.forward(ref.data());
        if (op == 2 || op == 4 || op == 6)
          for (std::size_t i = 0; i < nn; ++i) ref[i] *= m[i];
        const int from = op == 7 ? r0 : 0, to = op == 7 ? r1 : n;
        double err = 0, big = 0;
        for (int y = from; y < to; ++y)
          for (int xx = 0; xx < n; ++xx) {
            err = std::max(err, static_cast<double>(std::abs(a[y * n + xx] - ref[y * n + xx])));
            big = std::max(big, static_cast<double>(std::abs(ref[y * n + xx])));
          }
        close = close && err <= 8 * std::numeric_limits<T>::epsilon() * std::log2(double(nn)) * big;
      }
    }
  }
  check(same && close, sizeof(T) == 4 ? "transforms on a pool of 2: threaded == serial bitwise, == FFTW to rounding, float"
                                      : "transforms on a pool of 2: threaded == serial bitwise, == FFTW to rounding, double");
}

// NOPE on a sensor whose work is split over a pool of 2: threaded and serial runs give
// the same bits (same plans, same split, the norms' block sums added in block order),
// and no allocation. Against the same sensor on one thread (other plans: the 2-D
// transforms are FFTW's own there) the iterates differ by the plans' rounding, a few
// eps per transform, carried through a contracting iteration: the bound 1e3 eps
// (relative, max-norm over the pupil) is ~100x the differences seen and far below any
// wrong split (a missed share leaves O(1) errors).
template <class T>
void pool_nope_agrees() {
  const int n = 64;
  const auto p64 = fwfs::disc_pupil(n, 16);
  std::vector<T> pupil(p64.begin(), p64.end());
  fwfs::FftOptions opt;
  opt.planner = fwfs::Planner::Estimate;
  const auto masks = fwfs::sample(fwfs::masks::pyramid(n, 16), n);
  std::vector<T> w(n * n, T(1));
  w[20 * n + 30] = T(0);
  fwfs::Pool pool(2);
  fwfs::Sensor<T> sp(n, pupil.data(), masks, w.data(), opt, &pool), s1(n, pupil.data(), masks, w.data(), opt);
  fwfs::NopeOptions no;
  no.iterations = 5;
  fwfs::Nope<fwfs::Sensor<T>> np(sp, no), n1(s1, no);
  std::vector<T> truth(n * n), frame(n * n), a(n * n), b(n * n), c(n * n);
  for (int i = 0; i < n * n; ++i) truth[i] = T(0.2 * std::sin(0.05 * i) * pupil[i]);
  s1.intensity(truth.data(), frame.data());
  np.reconstruct(frame.data(), nullptr, a.data());
  long count = 0;
  fwfs::NopeReport ra;
  count = allocations_during([&] { ra = np.reconstruct(frame.data(), nullptr, a.data()); });
  pool.set_serial(true);
  const auto rb = np.reconstruct(frame.data(), nullptr, b.data());
  pool.set_serial(false);
  const auto rc = n1.reconstruct(frame.data(), nullptr, c.data());
  bool same = std::memcmp(a.data(), b.data(), a.size() * sizeof(T)) == 0 && ra.iterations == rb.iterations;
  for (int k = 0; k < ra.residuals; ++k) same = same && ra.residual_norms[k] == rb.residual_norms[k];
  double err = 0, big = 0;
  for (auto i : s1.support()) {
    err = std::max(err, std::abs(double(a[i]) - double(c[i])));
    big = std::max(big, std::abs(double(c[i])));
  }
  const double rel = err / big;
  std::printf("  NOPE %s on a pool of 2: %ld allocations; against one thread %.2g relative (bound %.2g)\n",
              sizeof(T) == 4 ? "float" : "double", count, rel, 1e3 * std::numeric_limits<T>::epsilon());
  check(same && count == 0 && rc.iterations == ra.iterations && rel <= 1e3 * std::numeric_limits<T>::epsilon(),
        sizeof(T) == 4 ? "NOPE on a pool of 2: threaded == serial bitwise, no allocation, == one thread to rounding, float"
                       : "NOPE on a pool of 2: threaded == serial bitwise, no allocation, == one thread to rounding, double");
}

// NOPE's commands fit (commands_fit.hpp: nested-dissection order, supernodal L D L^T in
// T, H_P^T row by row) against the same normal equations built here and solved densely
// in double, for a bilinear, a Gaussian (couplings reaching further: a wider separator)
// and a shifted mirror with frozen actuators. Bound: a Cholesky-type solve has a relative
// error of at most ~ cond(A) k eps (k the entries per column of L: a few hundred here),
// and in practice (a backward-stable solve of a well-conditioned system: cond ~20) a few
// eps; the bound cond(A) 10 eps (2-norm, relative to the increment c - c0) is 25-100x
// the errors seen (float 1.5-3e-7, double 1-2e-15) and far below a wrong ordering or
// split (an O(1) error). Also: frozen actuators keep c0 exactly, a pool of 2 gives the
// bits of a serial pool and of no pool, and fit() allocates nothing; the same for the
// float factor with a step of iterative refinement in double (its bound below).
template <class T>
void commands_fit_agrees() {
  const int n = 64, D = 28;
  const auto p64 = fwfs::disc_pupil(n, D);
  std::vector<T> pupil(p64.begin(), p64.end());
  fwfs::MirrorOptions bil, gau, moved;
  gau.influence = fwfs::Influence::Gaussian;
  moved.shift_x = 0.3, moved.shift_y = -0.2;
  const fwfs::MirrorOptions* opts[3] = {&bil, &gau, &moved};
  bool ok = true;
  for (int which = 0; which < 3; ++which) {
    fwfs::MirrorOptions mo = *opts[which];
    if (which == 2) {
      const fwfs::FriedDM<T> probe(D, n, pupil.data(), mo);
      mo.frozen = {probe.active()[100], probe.active()[300]};
    }
    const fwfs::FriedDM<T> dm(D, n, pupil.data(), mo);
    const double prior = 0.3;
    fwfs::CommandsFit<T, T> fit(dm, prior);  // the solve in T: float is the harder case
    const int na = dm.actuators();
    const auto& px = dm.pupil_pixels();
    const int np = static_cast<int>(px.size());
    // the normal equations, densely
    Eigen::MatrixXd Hp = Eigen::MatrixXd::Zero(np, na);
    for (int k = 0; k < np; ++k)
      for (typename std::decay_t<decltype(dm.influence())>::InnerIterator it(dm.influence(), px[k]); it; ++it)
        Hp(k, it.col()) = double(it.value());
    const Eigen::MatrixXd L = Eigen::MatrixXd(dm.laplacian());
    Eigen::MatrixXd HtH = Hp.transpose() * Hp, LtL = L.transpose() * L;
    const double mu = prior * HtH.trace() / LtL.trace(), eps = std::max(dm.regularisation(), 1e-9) * HtH.trace() / na;
    Eigen::MatrixXd A = HtH + mu * LtL + eps * Eigen::MatrixXd::Identity(na, na);
    std::vector<int> keep;
    for (int a = 0; a < na; ++a)
      if (!dm.frozen()[a]) keep.push_back(a);
    const int nk = static_cast<int>(keep.size());
    Eigen::MatrixXd Ak(nk, nk);
    for (int i = 0; i < nk; ++i)
      for (int j = 0; j < nk; ++j) Ak(i, j) = A(keep[i], keep[j]);
    Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(Ak, Eigen::EigenvaluesOnly);
    const double cond = es.eigenvalues().maxCoeff() / es.eigenvalues().minCoeff();
    std::mt19937 rng(7 + which);
    std::normal_distribution<double> g;
    std::vector<T> phi(n * n), phi0(n * n), c0(na), c(na), cs(na), cn(na);
    for (auto& v : phi) v = T(g(rng));
    for (auto& v : phi0) v = T(0.3 * g(rng) + 2);  // a piston the fit removes
    for (auto& v : c0) v = T(g(rng));
    Eigen::VectorXd d(np);
    for (int k = 0; k < np; ++k) d[k] = double(phi[px[k]]) - double(phi0[px[k]]);
    d.array() -= d.mean();
    const Eigen::VectorXd rhs = Hp.transpose() * d;
    Eigen::VectorXd rk(nk);
    for (int i = 0; i < nk; ++i) rk[i] = rhs[keep[i]];
    const Eigen::VectorXd xk = Ak.ldlt().solve(rk);
    fwfs::Pool pool(2);
    fit.fit(phi.data(), phi0.data(), c0.data(), c.data(), &pool);
    const long count = allocations_during([&] { fit.fit(phi.data(), phi0.data(), c0.data(), c.data(), &pool); });
    pool.set_serial(true);
    fit.fit(phi.data(), phi0.data(), c0.data(), cs.data(), &pool);
    fit.fit(phi.data(), phi0.data(), c0.data(), cn.data());
    double err = 0;
    bool frozen_kept = true;
    for (int a = 0; a < na; ++a)
      if (dm.frozen()[a]) frozen_kept = frozen_kept && c[a] == c0[a];
    for (int i = 0; i < nk; ++i) {
      const double e = (double(c[keep[i]]) - double(c0[keep[i]])) - xk[i];
      err += e * e;
    }
    const double rel = std::sqrt(err) / xk.norm(), bound = cond * 10 * std::numeric_limits<T>::epsilon();
    const bool same = std::memcmp(c.data(), cs.data(), na * sizeof(T)) == 0 &&
                      std::memcmp(c.data(), cn.data(), na * sizeof(T)) == 0;
    std::printf("  commands fit %s, %s mirror: %d actuators, L %zu entries in %zu supernodes, cond %.3g; "
                "against the dense double solve %.2g relative (bound %.2g); %ld allocations\n",
                sizeof(T) == 4 ? "float" : "double", which == 0 ? "bilinear" : which == 1 ? "Gaussian" : "shifted+frozen",
                na, fit.factor_entries(), fit.supernodes(), cond, rel, bound, count);
    ok = ok && rel <= bound && same && frozen_kept && count == 0;
    // the float factor with one step of iterative refinement in double: the error after
    // a step is the float solve's relative error squared (<= (cond 10 eps_float)^2 ~
    // 1e-10 here; seen ~1e-13) plus the residual's double rounding (cond 10 eps_double),
    // plus the output's rounding to T (T = float: the float bound itself)
    fwfs::CommandsFit<T, float> refined(dm, prior, 1);
    const double ef = 10 * cond * std::numeric_limits<float>::epsilon();
    const double rbound = std::max(ef * ef + cond * 10 * std::numeric_limits<double>::epsilon(),
                                   sizeof(T) == 4 ? bound : 0.0);
    std::vector<T> r2(na), rs(na);
    refined.fit(phi.data(), phi0.data(), c0.data(), c.data(), &pool);
    const long rcount = allocations_during([&] { refined.fit(phi.data(), phi0.data(), c0.data(), c.data(), &pool); });
    pool.set_serial(true);
    refined.fit(phi.data(), phi0.data(), c0.data(), rs.data(), &pool);
    pool.set_serial(false);
    refined.fit(phi.data(), phi0.data(), c0.data(), r2.data());
    double rerr = 0;
    for (int a = 0; a < na; ++a)
      if (dm.frozen()[a]) frozen_kept = frozen_kept && c[a] == c0[a];
    for (int i = 0; i < nk; ++i) {
      const double e = (double(c[keep[i]]) - double(c0[keep[i]])) - xk[i];
      rerr += e * e;
    }
    const double rrel = std::sqrt(rerr) / xk.norm();
    const bool rsame = std::memcmp(c.data(), rs.data(), na * sizeof(T)) == 0 &&
                       std::memcmp(c.data(), r2.data(), na * sizeof(T)) == 0;
    std::printf("    float solve + 1 refinement step: %.2g relative (bound %.2g); %ld allocations\n", rrel, rbound,
                rcount);
    ok = ok && rrel <= rbound && rsame && frozen_kept && rcount == 0;
  }
  check(ok, sizeof(T) == 4 ? "commands fit == the dense double solve to rounding, pool of 2 == serial == none bitwise, "
                             "frozen actuators kept, no allocation, float"
                           : "commands fit == the dense double solve to rounding, pool of 2 == serial == none bitwise, "
                             "frozen actuators kept, no allocation, double");
}

// NOPE's fused iteration (Sensor's residual_fused, adjoint_fused, derivative_fused; the
// next psi in the update's pass) against the plain calls of the same sensor, seen
// through a model that has only the basic interface: the same iterates and residual
// norms bit for bit (the same operations on each element, the norms in the same block
// order), with and without pixel weights, one and two channels, steepest descent and a
// fixed step, on one thread and on a pool of 2.
template <class T>
struct PlainSensor {  // the Sensor as a Model without its fused calls
  using Real = T;
  fwfs::Sensor<T>& s;
  std::size_t unknowns() const { return s.unknowns(); }
  std::size_t data_size() const { return s.data_size(); }
  const std::vector<Eigen::Index>& support() const { return s.support(); }
  void set_point(const T* x) { s.set_point(x); }
  double residual(const T* f, T* rw) { return s.residual(f, rw); }
  void adjoint_on_support(const T* rw, T* g) { s.adjoint_on_support(rw, g); }
  double derivative(const T* h, T* out) { return s.derivative(h, out); }
  const fwfs::Pool* pool() const { return s.pool(); }
};

template <class T>
void nope_fused_equals_plain() {
  const int n = 64;
  const auto p64 = fwfs::disc_pupil(n, 20);
  std::vector<T> pupil(p64.begin(), p64.end());
  auto two = fwfs::sample(fwfs::masks::pyramid(n, 16), n);
  const auto other = fwfs::sample(fwfs::masks::pyramid(n, 12), n);
  two.masks.push_back(other.masks[0]), two.weights.push_back(0.5);
  std::vector<T> w(n * n, T(1));
  w[20 * n + 30] = T(0), w[33 * n + 31] = T(2.5);
  fwfs::Pool pool(2);
  bool same = true, fewer = true;
  int cases = 0;
  // Estimate: FFTW's 2-D plans (the one-thread sensor's hooks run over the rows after the
  // backward transforms); Measure: plans chosen by timing, on one thread usually stack-
  // buffered passes (the hooks inside the last row pass's copy-out; see the description
  // check below); on the pool the hooks are off, the sensor's own passes run
  bool hooked_in_pass = false;
  for (fwfs::Planner planner : {fwfs::Planner::Estimate, fwfs::Planner::Measure})
  for (int channels : {1, 2})
    for (bool weighted : {false, true})
      for (const fwfs::Pool* pp : {static_cast<const fwfs::Pool*>(nullptr), static_cast<const fwfs::Pool*>(&pool)})
        for (fwfs::StepRule rule : {fwfs::StepRule::SteepestDescent, fwfs::StepRule::Fixed}) {
          const auto masks = channels == 1 ? fwfs::sample(fwfs::masks::pyramid(n, 16), n) : two;
          fwfs::FftOptions opt;
          opt.planner = planner;
          fwfs::Sensor<T> s(n, pupil.data(), masks, weighted ? w.data() : nullptr, opt, pp);
          hooked_in_pass = hooked_in_pass || (s.transform_hooks() &&
                                              s.fft_description().find("(fwfs-column-row-passes") != std::string::npos);
          PlainSensor<T> plain{s};
          fwfs::NopeOptions no;
          no.iterations = 6, no.step = rule, no.fixed_step = 0.05;
          fwfs::Nope<fwfs::Sensor<T>> nf(s, no);
          fwfs::Nope<PlainSensor<T>> np(plain, no);
          std::vector<T> truth(n * n), frame(n * n), a(n * n), b(n * n), ha(6 * n * n), hb(6 * n * n);
          for (int i = 0; i < n * n; ++i) truth[i] = T(0.3 * std::sin(0.07 * i) * pupil[i]);
          s.intensity(truth.data(), frame.data());
          const auto c0 = pool.barriers();
          const auto ra = nf.reconstruct(frame.data(), nullptr, a.data(), ha.data());
          const auto c1 = pool.barriers();
          const auto rb = np.reconstruct(frame.data(), nullptr, b.data(), hb.data());
          const auto c2 = pool.barriers();
          // on the pool, with steepest descent: 3 barriers fewer an iteration (one channel:
          // the adjoint's product, ||g||^2 and the derivative's input, the psi pass; two
          // channels: the last two), less the first psi pass
          if (pp && rule == fwfs::StepRule::SteepestDescent)
            fewer = fewer && (c2 - c1) - (c1 - c0) == static_cast<std::uint64_t>(channels == 1 ? 4 * 6 - 1 : 3 * 6 - 1);
          bool ok = ra.iterations == rb.iterations && ra.residuals == rb.residuals && ra.status == rb.status &&
                    std::memcmp(a.data(), b.data(), a.size() * sizeof(T)) == 0 &&
                    std::memcmp(ha.data(), hb.data(), ha.size() * sizeof(T)) == 0;
          for (int k = 0; ok && k < ra.residuals; ++k) ok = ra.residual_norms[k] == rb.residual_norms[k];
          same = same && ok && ra.iterations == 6;
          ++cases;
        }
  std::printf("  NOPE fused: a one-thread backward of column then row passes (hooks in its copy-out) planned: %s\n",
              hooked_in_pass ? "yes" : "no");
  check(same && fewer && cases == 32,
        sizeof(T) == 4 ? "NOPE fused iteration == the plain calls bitwise (32 cases), fewer pool barriers, float"
                       : "NOPE fused iteration == the plain calls bitwise (32 cases), fewer pool barriers, double");
}

// detail::RunningBlockedSum (reduce.hpp), the sum a transform's copy-out hook feeds run
// by run, against blocked_sum over the same terms: the same bits for every split of
// [0, n) into adjacent runs (runs of a 160-pixel row, of odd lengths that cross the
// lanes' groups and the 1024-element blocks, one element at a time), n with a short last
// block whose length is not a multiple of the lanes (its tail), in double and float lanes.
template <class Acc>
bool running_sum_equals_blocked(std::size_t n) {
  std::vector<float> x(n);
  for (std::size_t i = 0; i < n; ++i) x[i] = float(std::sin(0.37 * double(i)) * (1.0 + 1e-3 * double(i % 97)));
  auto term = [&](std::size_t i) { return Acc(x[i]) * Acc(x[i]); };
  const double ref = fwfs::detail::blocked_sum<Acc>(n, [](std::size_t, std::size_t) {}, term);
  bool ok = true;
  for (std::size_t run : {std::size_t(160), std::size_t(1), std::size_t(7), std::size_t(1023), std::size_t(1500)}) {
    fwfs::detail::RunningBlockedSum<Acc> sum(n);
    for (std::size_t i0 = 0; i0 < n; i0 += run) sum.add(i0, std::min(n, i0 + run), term);
    ok = ok && sum.total() == ref;
  }
  return ok;
}

void running_blocked_sum() {
  bool ok = true;
  for (std::size_t n : {std::size_t(25600), std::size_t(9216), std::size_t(5000), std::size_t(1029), std::size_t(3)})
    ok = ok && running_sum_equals_blocked<double>(n) && running_sum_equals_blocked<float>(n);
  check(ok, "RunningBlockedSum fed in runs == blocked_sum bitwise (5 sizes, 5 run lengths, double and float lanes)");
}

// detail::sincos (float), the phase's cos and sin of set_phase, against double std::cos,
// std::sin: its reduction by pi/2 is exact to float rounding up to kSincosReduceLimit,
// its polynomials ~1 ulp on [-pi/4, pi/4], so the error is a few float ulps of 1: the
// bound 2 eps_32 = 2.4e-7. Beyond the limit (and for inf) std::sin/cos are used; NaN
// gives NaN.
void sincos_accuracy() {
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> wide(-fwfs::detail::kSincosReduceLimit, fwfs::detail::kSincosReduceLimit),
      narrow(-10, 10);
  const std::size_t m = 100000;
  std::vector<float> x(m), c(m), s(m);
  for (std::size_t i = 0; i < m; ++i) x[i] = static_cast<float>(i % 2 ? wide(rng) : narrow(rng));
  x[0] = 0.f, x[1] = -0.f, x[2] = 1e-30f, x[3] = fwfs::detail::kSincosReduceLimit, x[4] = 1.5707964f;
  fwfs::detail::sincos(x.data(), c.data(), s.data(), m);
  double err = 0;
  for (std::size_t i = 0; i < m; ++i)
    err = std::max({err, std::abs(c[i] - std::cos(double(x[i]))), std::abs(s[i] - std::sin(double(x[i])))});
  float y[4] = {1e5f, std::numeric_limits<float>::infinity(), std::numeric_limits<float>::quiet_NaN(), 1.0f}, cy[4], sy[4];
  fwfs::detail::sincos(y, cy, sy, 4);  // a block beyond the limit: std::cos, std::sin
  const bool big = cy[0] == std::cos(1e5f) && sy[0] == std::sin(1e5f) && std::isnan(cy[1]) && std::isnan(sy[2]) &&
                   cy[3] == std::cos(1.0f);
  float z[2] = {std::numeric_limits<float>::quiet_NaN(), 2.0f}, cz[2], sz[2];
  fwfs::detail::sincos(z, cz, sz, 2);
  const bool nan = std::isnan(cz[0]) && std::isnan(sz[0]) && std::abs(cz[1] - std::cos(2.0)) <= 2.4e-7;
  std::printf("  sincos (float): max error %.3g against double (bound 2.4e-7)\n", err);
  check(err <= 2.4e-7 && sz[1] != 0 && big && nan && s[0] == 0.f && c[0] == 1.f,
        "sincos (float): within 2 eps_32 of double cos, sin; std:: beyond the limit; NaN gives NaN");
}

// The pipeline with threads = 2: no allocation in process() (refused frames and a swap
// included); the same commands bit for bit threaded and serial; a refused frame changes
// no state (the commands after it are those of a pipeline that never saw it, bitwise:
// the estimated plans are the same in both); the commands of threads = 1 to rounding
// (other plans; the bound as in pool_nope_agrees, on the integrated commands).
template <class T>
void pipeline_threads(fwfs::SeedKind seed = fwfs::SeedKind::MvmFullFrame) {
  auto cal = small_calibration<T>(seed, 1);
  if (seed == fwfs::SeedKind::PCuReD) {  // 12 x 12 slope maps: taps, zero references, 2 x 2 domains
    cal.bad_pixels.clear();  // and no bad pixel: the preprocessing's contiguous path
    cal.R.clear(), cal.reference.clear();
    cal.taps_x = cal.taps_y = {-0.2, 1.0, -0.2};
    cal.reference_x.assign(144, T(0)), cal.reference_y.assign(144, T(0));
    cal.domains = 2;
  }
  cal.options.threads = 2;
  fwfs::Pipeline<T> p(cal), q(cal);
  auto cal1 = cal;
  cal1.options.threads = 1;
  fwfs::Pipeline<T> p1(cal1);
  const std::size_t nn = p.frame_size(), na = static_cast<std::size_t>(p.actuators());
  std::vector<T> phi(nn), bad;
  std::vector<std::vector<T>> frames(6, std::vector<T>(nn));
  for (int f = 0; f < 6; ++f) {
    for (std::size_t i = 0; i < nn; ++i) phi[i] = T(0.2 * std::sin(0.03 * double(i) + 0.4 * f));
    const_cast<fwfs::Sensor<T>&>(p1.stages().sensor()).intensity(phi.data(), frames[f].data());
  }
  bad = frames[0];
  bad[100] = std::numeric_limits<T>::quiet_NaN();
  std::vector<T> zero(nn, T(0)), cp(na), cq(na), c1(na), before(na);
  bool same = true, kept = true;
  double err = 0, big = 0;
  for (int f = 0; f < 6; ++f) {
    // p sees a refused frame (NaN, then no flux) before each frame; q and p1 do not
    std::copy(p.commands(), p.commands() + na, before.begin());
    const auto sb = p.process(bad.data(), cp.data());
    const auto sz = p.process(zero.data(), cp.data());
    kept = kept && fwfs::refused(sb) && fwfs::refused(sz) && std::equal(before.begin(), before.end(), cp.begin()) &&
           std::equal(before.begin(), before.end(), p.commands());
    p.stages().pool()->set_serial(f % 2 == 1);  // every other frame of p serial
    const auto s = p.process(frames[f].data(), cp.data());
    q.process(frames[f].data(), cq.data());
    p1.process(frames[f].data(), c1.data());
    same = same && s == fwfs::PipelineStatus::Ok && std::memcmp(cp.data(), cq.data(), na * sizeof(T)) == 0;
    for (std::size_t a = 0; a < na; ++a) {
      err = std::max(err, std::abs(double(cp[a]) - double(c1[a])));
      big = std::max(big, std::abs(double(c1[a])));
    }
  }
  p.stages().pool()->set_serial(false);
  auto next = std::make_unique<fwfs::PipelineStages<T>>(cal);
  int refused = 0;
  const long count = allocations_during([&] {
    for (int k = 0; k < 30; ++k) refused += fwfs::refused(p.process((k % 5 == 4 ? bad : frames[k % 6]).data(), cp.data()));
  });
  p.offer(std::move(next));
  const long swap = allocations_during([&] { p.process(frames[0].data(), cp.data()); });
  const double rel = err / big;
  std::printf("  pipeline %s, seed %s, 2 threads: %ld allocations in 30 frames (%d refused), %ld in the swap; against "
              "1 thread %.2g relative\n", sizeof(T) == 4 ? "float" : "double", fwfs::to_string(seed), count, refused,
              swap, rel);
  const std::string what = std::string("pipeline threads = 2, seed ") + fwfs::to_string(seed) +
                           ": no allocation, threaded == serial == a twin bitwise, refusals keep the state, == "
                           "threads = 1 to rounding, " + (sizeof(T) == 4 ? "float" : "double");
  check(same && kept && count == 0 && swap == 0 && refused == 6 && p.collect() == 1 &&
            rel <= 1e3 * std::numeric_limits<T>::epsilon(),
        what.c_str());
}

// Frames processed on a pool of 2 (the workers' hand-over of every pass) under TSan.
void pipeline_threads_concurrent() {
  auto cal = small_calibration<float>(fwfs::SeedKind::MvmSlopes, 7, 2);
  cal.options.threads = 2;
  fwfs::Pipeline<float> p(cal);
  const std::size_t nn = p.frame_size();
  std::vector<float> frame(nn), zero(nn, 0.f), cmd(static_cast<std::size_t>(p.actuators()));
  const_cast<fwfs::Sensor<float>&>(p.stages().sensor()).intensity(zero.data(), frame.data());
  int bad = 0;
  for (int k = 0; k < 40; ++k) {
    bad += fwfs::refused(p.process(frame.data(), cmd.data())) ? 1 : 0;
    for (float v : cmd) bad += std::isfinite(v) ? 0 : 1;
  }
  check(bad == 0, "40 frames on a pool of 2 threads");
  // the PCuReD seed: the slopes and PCuReD's rows and passes split as well
  auto cp = small_calibration<float>(fwfs::SeedKind::PCuReD, 7, 2);
  cp.R.clear(), cp.reference.clear();
  cp.taps_x = cp.taps_y = {-0.2, 1.0, -0.2};
  cp.reference_x.assign(144, 0.f), cp.reference_y.assign(144, 0.f);
  cp.domains = 2;
  cp.options.threads = 2;
  fwfs::Pipeline<float> q(cp);
  int bad_p = 0;
  for (int k = 0; k < 40; ++k) {
    bad_p += fwfs::refused(q.process(frame.data(), cmd.data())) ? 1 : 0;
    for (float v : cmd) bad_p += std::isfinite(v) ? 0 : 1;
  }
  check(bad_p == 0, "40 frames of a PCuReD-seeded pipeline on a pool of 2 threads");
}

#if defined(__has_feature)
#define FWFS_TEST_HAS(x) __has_feature(x)
#else
#define FWFS_TEST_HAS(x) 0
#endif
constexpr const char* kSanitizers =
#if defined(__SANITIZE_THREAD__) || FWFS_TEST_HAS(thread_sanitizer)
    " thread"
#endif
#if defined(__SANITIZE_ADDRESS__) || FWFS_TEST_HAS(address_sanitizer)
    " address"
#endif
    "";

// The tests of concurrent use (run alone under TSan: `test_core concurrency`).
void concurrency_tests() {
  pipeline_swap_from_another_thread();
  telemetry_drained_from_another_thread();
  shared_plan_from_threads();
  concurrent_planning();
  pool_splits_and_dispatches();
  pipeline_threads_concurrent();
}

int main(int argc, char** argv) {
  if (argc > 1 && std::string(argv[1]) == "concurrency") {
    std::printf("sanitizers:%s\n", kSanitizers);
    concurrency_tests();
    std::printf("%d passed, %d failed\n", g_passed, g_failed);
    return g_failed == 0 ? 0 : 1;
  }
  std::printf("allocation counting %s\n", kCounting ? "on" : "off");
  std::printf("sanitizers:%s\n", kSanitizers);
  counter_sees_allocations();
  no_allocation<float>("no allocation after construction, float", 1);
  no_allocation<double>("no allocation after construction, double", 1);
  no_allocation<float>("no allocation after construction, float, FFTW threads", 2);
  no_allocation<float>("no allocation after construction, float, measured plans", 1, fwfs::Planner::Measure);
  no_allocation<double>("no allocation after construction, double, measured plans", 1, fwfs::Planner::Measure);
  fft_sizes_allocation();
  chosen_plans_agree<float>();
  chosen_plans_agree<double>();
  nope_no_allocation<float>();
  nope_no_allocation<double>();
  command_nope_no_allocation<float>();
  command_nope_no_allocation<double>();
  command_nope_no_allocation<float, fwfs::FineModel>();
  command_nope_no_allocation<double, fwfs::FineModel>();
  subpixel_nope_no_allocation<float>();
  subpixel_nope_no_allocation<double>();
  mirror_and_mvm_no_allocation();
  mvm_and_pcured_statuses();
  pcured_replay_equals_reference();
  pipeline_no_allocation<float>();
  pipeline_no_allocation<double>();
  pool_transforms_agree<float>();
  pool_transforms_agree<double>();
  pool_nope_agrees<float>();
  pool_nope_agrees<double>();
  nope_fused_equals_plain<float>();
  nope_fused_equals_plain<double>();
  running_blocked_sum();
  sincos_accuracy();
  pipeline_threads<float>();
  pipeline_threads<double>();
  pipeline_threads<float>(fwfs::SeedKind::PCuReD);
  pipeline_threads<double>(fwfs::SeedKind::PCuReD);
  commands_fit_agrees<float>();
  commands_fit_agrees<double>();
  concurrency_tests();
  std::printf("%d passed, %d failed\n", g_passed, g_failed);
  return g_failed == 0 ? 0 : 1;
}
