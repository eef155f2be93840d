// C++ side of the calibration-file tests (fwfs/calibration_file.hpp), run by
// tests/test_calibration_file.py:
//
//   test_calibration_file selftest DIR        C++ alone: save/load round trips (float and
//                                             double, MVM and PCuReD, an odd grid), the
//                                             refusals of save_calibration and of a
//                                             missing file; "selftest: N passed, M failed"
//   test_calibration_file dump FILE T         load FILE as Calibration<T> (T: float or
//                                             double) and print its summary (below)
//   test_calibration_file copy IN OUT T       load IN, save it to OUT, print the summary
//   test_calibration_file run FILE T          load FILE, build a Pipeline<T>, process
//                                             the model's flat frame, print the status
//
// A file that load_calibration refuses prints "refused: <message>" and exits with 3.
// The summary has one line per field: scalars as text (reals with 17 significant
// digits), arrays as "name count checksum" with the checksum of the values' bytes (wsum
// below; masks in FFT order, the order of fwfs::MaskSet), so that Python can check every
// value bit for bit.
#include <fwfs/calibration_file.hpp>
#include <fwfs/pupil.hpp>

#include <cmath>
#include <complex>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <functional>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

namespace {

// Checksum of a byte string: zero-padded to whole 8-byte little-endian words w_i
// (i = 1, 2, ...), the sum modulo 2^64 of splitmix64(w_i + i * 0x9E3779B97F4A7C15): any
// change of a value or of the order of unequal values changes it (but by chance).
std::uint64_t wsum(const void* data, std::size_t bytes) {
  const auto* p = static_cast<const unsigned char*>(data);
  std::uint64_t sum = 0;
  for (std::size_t i = 0; i * 8 < bytes; ++i) {
    std::uint64_t w = 0;
    for (std::size_t j = 0; j < 8 && i * 8 + j < bytes; ++j) w |= static_cast<std::uint64_t>(p[i * 8 + j]) << (8 * j);
    std::uint64_t z = w + (static_cast<std::uint64_t>(i) + 1) * 0x9E3779B97F4A7C15ull;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    sum += z ^ (z >> 31);
  }
  return sum;
}

template <class E>
void line(const char* name, const std::vector<E>& v) {
  std::printf("%s %zu %llu\n", name, v.size(), static_cast<unsigned long long>(wsum(v.data(), v.size() * sizeof(E))));
}

void real(const char* name, double v) { std::printf("%s %.17g\n", name, v); }

template <class T>
void summary(const fwfs::Calibration<T>& c) {
  std::printf("n %d\n", c.n);
  std::printf("seed %s\n", fwfs::to_string(c.seed));
  std::printf("mask_name %s\n", c.masks.name.c_str());
  std::printf("channels %zu\n", c.masks.masks.size());
  std::vector<std::complex<double>> masks;
  for (const auto& m : c.masks.masks) masks.insert(masks.end(), m.begin(), m.end());
  line("masks", masks);
  line("weights", c.masks.weights);
  std::vector<double> images;
  for (const auto& i : c.masks.images) images.push_back(i.dy), images.push_back(i.dx);
  line("images", images);
  line("slope_x", c.masks.slope_x);
  line("slope_y", c.masks.slope_y);
  line("pupil", c.pupil);
  std::printf("subapertures %d\n", c.subapertures);
  line("active", c.mirror.active);
  line("frozen", c.mirror.frozen);
  std::printf("influence %s\n", c.mirror.influence == fwfs::Influence::Gaussian ? "gaussian" : "bilinear");
  real("coupling", c.mirror.coupling);
  real("mirror_regularisation", c.mirror.regularisation);
  real("mirror_shift_y", c.mirror.shift_y);
  real("mirror_shift_x", c.mirror.shift_x);
  line("background", c.background);
  line("flat", c.flat);
  line("bad_pixels", c.bad_pixels);
  line("R", c.R);
  line("reference", c.reference);
  line("taps_x", c.taps_x);
  line("taps_y", c.taps_y);
  line("reference_x", c.reference_x);
  line("reference_y", c.reference_y);
  std::printf("domains %d\n", c.domains);
  std::printf("row_width %d\n", c.row_width);
  line("row_x", c.row_x);
  line("row_y", c.row_y);
  const auto& o = c.options;
  std::printf("iterations %d\n", o.iterations);
  real("alpha", o.alpha);
  real("prior", o.prior);
  real("gain", o.gain);
  real("leak", o.leak);
  real("clip", o.clip);
  real("saturation", o.saturation);
  real("max_saturated", o.max_saturated);
  std::printf("telemetry %d\n", o.telemetry);
  std::printf("telemetry_frames %d\n", o.telemetry_frames ? 1 : 0);
  real("lock_factor", o.lock_factor);
  std::printf("lock_frames %d\n", o.lock_frames);
  std::printf("lock_memory %d\n", o.lock_memory);
  std::printf("fft_threads %d\n", c.fft.threads);
  std::printf("fft_planner %s\n", fwfs::calibration_detail::planner_name(c.fft.planner));
}

template <class T>
int run(const std::string& path) {
  const auto cal = fwfs::load_calibration<T>(path);
  fwfs::Pipeline<T> p(cal);
  std::vector<T> pupil(cal.pupil.begin(), cal.pupil.end());
  fwfs::Sensor<T> model(cal.n, pupil.data(), cal.masks, nullptr, cal.fft);
  std::vector<T> zero(pupil.size(), T(0)), frame(pupil.size()), u(static_cast<std::size_t>(p.actuators()));
  model.intensity(zero.data(), frame.data());
  fwfs::PipelineStatus s = fwfs::PipelineStatus::Ok;
  for (int k = 0; k < 3; ++k) s = p.process(frame.data(), u.data());
  bool finite = true;
  for (T v : u) finite = finite && std::isfinite(v);
  std::printf("pipeline %s actuators %d finite %d\n", fwfs::to_string(s), p.actuators(), finite ? 1 : 0);
  return 0;
}

// ---- the C++-only checks ----

int passed = 0, failed = 0;

void check(bool ok, const std::string& what) {
  std::printf("%s %s\n", ok ? "ok  " : "FAIL", what.c_str());
  (ok ? passed : failed) += 1;
}

// True when f throws E whose message contains every one of `words`.
template <class E>
bool throws(const std::function<void()>& f, std::initializer_list<const char*> words) {
  try {
    f();
  } catch (const E& e) {
    const std::string m = e.what();
    for (const char* w : words)
      if (m.find(w) == std::string::npos) {
        std::printf("     message without '%s': %s\n", w, m.c_str());
        return false;
      }
    return true;
  } catch (const std::exception& e) {
    std::printf("     other exception: %s\n", e.what());
  }
  return false;
}

template <class A, class B>
bool same(const std::vector<A>& a, const std::vector<B>& b) {
  if (a.size() != b.size()) return false;
  for (std::size_t i = 0; i < a.size(); ++i)
    if (std::memcmp(&a[i], &b[i], sizeof(A)) != 0) return false;
  return true;
}

// every field, bit for bit (R and the references after conversion to U)
template <class T, class U>
bool equal(const fwfs::Calibration<T>& a, const fwfs::Calibration<U>& b) {
  auto conv = [](const std::vector<T>& v) { return std::vector<U>(v.begin(), v.end()); };
  bool ok = a.n == b.n && same(a.pupil, b.pupil) && a.masks.n == b.masks.n && a.masks.name == b.masks.name &&
            a.masks.masks.size() == b.masks.masks.size() && same(a.masks.weights, b.masks.weights) &&
            a.masks.images.size() == b.masks.images.size() && same(a.masks.slope_x, b.masks.slope_x) &&
            same(a.masks.slope_y, b.masks.slope_y) && a.subapertures == b.subapertures &&
            a.mirror.influence == b.mirror.influence && a.mirror.coupling == b.mirror.coupling &&
            a.mirror.regularisation == b.mirror.regularisation && same(a.mirror.active, b.mirror.active) &&
            a.mirror.shift_y == b.mirror.shift_y && a.mirror.shift_x == b.mirror.shift_x &&
            same(a.mirror.frozen, b.mirror.frozen) &&
            same(a.background, b.background) && same(a.flat, b.flat) && same(a.bad_pixels, b.bad_pixels) &&
            a.seed == b.seed && same(conv(a.R), b.R) && same(conv(a.reference), b.reference) &&
            same(a.taps_x, b.taps_x) && same(a.taps_y, b.taps_y) && same(conv(a.reference_x), b.reference_x) &&
            same(conv(a.reference_y), b.reference_y) && a.domains == b.domains && a.row_width == b.row_width &&
            same(a.row_x, b.row_x) && same(a.row_y, b.row_y) && a.fft.threads == b.fft.threads &&
            a.fft.planner == b.fft.planner;
  for (std::size_t c = 0; ok && c < a.masks.masks.size(); ++c) ok = same(a.masks.masks[c], b.masks.masks[c]);
  for (std::size_t i = 0; ok && i < a.masks.images.size(); ++i)
    ok = a.masks.images[i].dy == b.masks.images[i].dy && a.masks.images[i].dx == b.masks.images[i].dx;
  const auto &p = a.options, &q = b.options;
  return ok && p.iterations == q.iterations && p.alpha == q.alpha && p.prior == q.prior && p.gain == q.gain &&
         p.leak == q.leak && p.clip == q.clip && p.saturation == q.saturation && p.max_saturated == q.max_saturated &&
         p.telemetry == q.telemetry && p.telemetry_frames == q.telemetry_frames && p.lock_factor == q.lock_factor &&
         p.lock_frames == q.lock_frames && p.lock_memory == q.lock_memory;
}

// A small pyramid calibration made in C++ (n = 32, D = 8, 8 subapertures).
fwfs::Calibration<double> made(fwfs::SeedKind seed, int n = 32) {
  std::mt19937_64 gen(7);
  std::normal_distribution<double> g;
  fwfs::Calibration<double> c;
  c.n = n;
  c.pupil = fwfs::disc_pupil(n, 8.0);
  c.masks = fwfs::sample(fwfs::masks::pyramid(n, n / 4), n);
  c.fft.planner = fwfs::Planner::Estimate;
  c.subapertures = 8;
  c.mirror.influence = fwfs::Influence::Gaussian;
  c.mirror.coupling = 0.2;
  c.background.assign(static_cast<std::size_t>(n) * n, 0.0);
  c.background[3] = -0.0;
  c.background[5] = 1e-310;  // subnormal
  c.bad_pixels.assign(static_cast<std::size_t>(n) * n, 0);
  c.bad_pixels[0] = 1;
  c.seed = seed;
  const auto na = fwfs::FriedDM<double>(c.subapertures, n, c.pupil.data(), c.mirror).active().size();
  if (seed == fwfs::SeedKind::PCuReD) {
    c.taps_x = {0.25, 0.5, 0.25};
    c.taps_y = {0.1, 0.2, 0.4, 0.2, 0.1};
    for (int i = 0; i < 64; ++i) c.reference_x.push_back(g(gen)), c.reference_y.push_back(g(gen));
    c.domains = 2;
  } else {
    const std::size_t len = static_cast<std::size_t>(n) * n;
    for (std::size_t i = 0; i < na * len; ++i) c.R.push_back(1e-3 * g(gen));
    for (std::size_t i = 0; i < len; ++i) c.reference.push_back(g(gen));
  }
  c.options.gain = 0.1 + 0.2;  // 0.30000000000000004: needs 17 digits
  c.options.clip = 1.2345678901234567e-100;
  c.options.telemetry_frames = true;
  c.options.lock_factor = 4.25;
  c.options.lock_frames = 3;
  c.options.lock_memory = 70;
  return c;
}

int selftest(const std::string& dir) {
  namespace fs = std::filesystem;
  const std::string base = dir + "/self";
  // round trips
  for (auto seed : {fwfs::SeedKind::MvmFullFrame, fwfs::SeedKind::PCuReD}) {
    const std::string path = base + "_" + fwfs::to_string(seed) + ".fits";
    auto c = made(seed);
    fwfs::save_calibration(path, c);
    const auto d = fwfs::load_calibration<double>(path);
    c.mirror.active = fwfs::FriedDM<double>(c.subapertures, c.n, c.pupil.data(), c.mirror).active();
    check(equal(c, d), std::string("double round trip, ") + fwfs::to_string(seed) +
                           " (empty active written as the mirror's)");
    const auto f = fwfs::load_calibration<float>(path);
    check(equal(c, f), std::string("double file loaded as float, ") + fwfs::to_string(seed));
    fwfs::save_calibration(path + ".f.fits", f);
    check(equal(f, fwfs::load_calibration<float>(path + ".f.fits")),
          std::string("float round trip, ") + fwfs::to_string(seed));
    check(throws<std::runtime_error>([&] { fwfs::save_calibration(path, c); }, {path.c_str(), "exists", "overwrite"}),
          "save refuses an existing file without overwrite");
    c.options.gain = 0.5;
    fwfs::save_calibration(path, c, true);
    check(fwfs::load_calibration<double>(path).options.gain == 0.5, "save replaces it with overwrite = true");
  }
  {
    // an odd grid: the centred <-> FFT reordering is not its own inverse there
    auto c = made(fwfs::SeedKind::MvmFullFrame, 31);
    std::mt19937_64 gen(3);
    std::normal_distribution<double> g;
    for (auto& v : c.masks.masks[0]) v = {g(gen), g(gen)};
    const std::string path = base + "_odd.fits";
    fwfs::save_calibration(path, c);
    auto d = fwfs::load_calibration<double>(path);
    c.mirror.active = d.mirror.active;
    check(equal(c, d), "odd grid (n = 31) round trip");
  }
  {
    // a row-global PCuReD seed (format version 3): its packed operators, sized by the
    // pipeline's own geometry, round trip bit for bit and seed a pipeline
    auto c = made(fwfs::SeedKind::PCuReD);
    const std::string path = base + "_rows.fits";
    const auto na = fwfs::FriedDM<double>(c.subapertures, c.n, c.pupil.data(), c.mirror).active();
    std::vector<int> valid(64, 0);
    {
      std::vector<double> pupil = c.pupil;
      fwfs::ImageGeometry<double> geo(c.n, pupil.data(), c.masks.images, c.masks.slope_x, c.masks.slope_y);
      for (int q : geo.box_pupil_pixels()) valid[static_cast<std::size_t>(q)] = 1;
    }
    fwfs::PCuReD<double> probe(8, valid, na, {1.0}, {1.0}, 1);  // the pipeline's own sizes
    c.row_width = 1;
    std::mt19937_64 gen(11);
    std::normal_distribution<double> g;
    for (std::size_t i = 0; i < probe.row_packed_size(1, 0); ++i) c.row_x.push_back(1e-2 * g(gen));
    for (std::size_t i = 0; i < probe.row_packed_size(1, 1); ++i) c.row_y.push_back(1e-2 * g(gen));
    fwfs::save_calibration(path, c);
    auto d = fwfs::load_calibration<double>(path);
    c.mirror.active = d.mirror.active;
    check(equal(c, d) && d.row_width == 1, "row-global PCuReD round trip (ROWWIDTH, ROW_X, ROW_Y)");
    check(equal(c, fwfs::load_calibration<float>(path)), "row-global PCuReD loaded as float");
    bool built = true;
    try {
      fwfs::Pipeline<float> run(fwfs::load_calibration<float>(path));
    } catch (const std::exception&) {
      built = false;
    }
    check(built, "a pipeline is built from a row-global calibration");
    auto wrong = d;
    wrong.row_x.pop_back();
    check(throws<std::invalid_argument>([&] { fwfs::Pipeline<double> p(wrong); },
                                        {"row_x, row_y", "packed coefficients", "width 1"}),
          "the pipeline refuses a packed operator of the wrong length, naming it");
    wrong = d;
    wrong.row_width = 8;
    check(throws<std::invalid_argument>([&] { fwfs::Pipeline<double> p(wrong); }, {"row_width", "[0, 7]"}),
          "the pipeline refuses a width >= the subapertures");
    wrong = d;
    wrong.row_y[3] = std::nan("");
    check(throws<std::invalid_argument>([&] { fwfs::Pipeline<double> p(wrong); }, {"py", "coefficient 3"}),
          "the pipeline refuses a non-finite coefficient");
    wrong = d;
    wrong.row_width = -1;
    check(throws<std::invalid_argument>([&] { fwfs::save_calibration(base + "_rows_bad.fits", wrong); },
                                        {"row_x, row_y", "none with the taps"}),
          "save refuses operators with the taps");
  }
  // refusals of save: nothing is written
  const std::string bad = base + "_bad.fits";
  auto c = made(fwfs::SeedKind::MvmFullFrame);
  auto broken = c;
  broken.pupil.pop_back();
  check(throws<std::invalid_argument>([&] { fwfs::save_calibration(bad, broken); }, {"pupil", "n*n"}),
        "save refuses a pupil of the wrong size");
  broken = c;
  broken.R.pop_back();
  check(throws<std::invalid_argument>([&] { fwfs::save_calibration(bad, broken); },
                                      {"R:", "actuators x signal length"}),
        "save refuses an R of the wrong size");
  broken = c;
  broken.options.alpha = std::nan("");
  check(throws<std::invalid_argument>([&] { fwfs::save_calibration(bad, broken); }, {"options.alpha", "finite"}),
        "save refuses a non-finite option");
  broken = c;
  broken.masks.name = "name\twith a tab";
  check(throws<std::invalid_argument>([&] { fwfs::save_calibration(bad, broken); }, {"masks.name", "ASCII"}),
        "save refuses a mask name a FITS string cannot hold");
  broken = c;
  broken.mirror.active = {5, 3};
  check(throws<std::invalid_argument>([&] { fwfs::save_calibration(bad, broken); }, {"mirror.active", "increasing"}),
        "save refuses unordered active actuators");
  check(throws<std::runtime_error>([&] { fwfs::save_calibration(dir + "/no/such/dir/x.fits", c); },
                                   {"save_calibration", "no/such/dir/x.fits", "temporary file"}),
        "save into a missing directory fails with the path named");
  bool clean = !fs::exists(bad);
  for (const auto& e : fs::directory_iterator(dir)) clean = clean && e.path().extension() != ".tmp";
  check(clean, "no file and no temporary file left by the refusals");
  check(throws<std::runtime_error>([&] { fwfs::load_calibration<float>(base + "_missing.fits"); },
                                   {"load_calibration", "_missing.fits", "no such file"}),
        "load of a missing file names it");
  std::printf("selftest: %d passed, %d failed\n", passed, failed);
  return failed ? 1 : 0;
}

int usage() {
  std::fprintf(stderr, "usage: test_calibration_file selftest DIR | dump FILE T | copy IN OUT T | run FILE T\n");
  return 2;
}

template <class T>
int command(const std::string& cmd, int argc, char** argv) {
  if (cmd == "dump") {
    summary(fwfs::load_calibration<T>(argv[2]));
    return 0;
  }
  if (cmd == "copy" && argc == 5) {
    const auto c = fwfs::load_calibration<T>(argv[2]);
    fwfs::save_calibration(argv[3], c);
    summary(c);
    return 0;
  }
  if (cmd == "run") return run<T>(argv[2]);
  return usage();
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 3) return usage();
  const std::string cmd = argv[1];
  try {
    if (cmd == "selftest") return selftest(argv[2]);
    if (argc < 4) return usage();
    const std::string t = argv[argc - 1];
    if (t == "float") return command<float>(cmd, argc, argv);
    if (t == "double") return command<double>(cmd, argc, argv);
    return usage();
  } catch (const std::runtime_error& e) {
    std::printf("refused: %s\n", e.what());
    return 3;
  } catch (const std::exception& e) {
    std::printf("error: %s\n", e.what());
    return 4;
  }
}
