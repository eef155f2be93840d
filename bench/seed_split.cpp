// bench/seed_split.cpp -- the seed stage (slopes + PCuReD) and the commands fit at the ELT
// case (N = 160, D = 74, 4-sided pyramid, float32, PCuReD on 2 x 2 domains with 9 taps,
// the float32 fit of 4453 actuators) on 1 thread, on a pool of 2 and on the pool run
// serially; the loop thread pinned to CPU a, the worker to CPU b.
//
//   g++ -O3 -std=c++17 -DFWFS_POOL_TRACE -I cpp/include -I /usr/include/eigen3 \
//       bench/seed_split.cpp -o /tmp/seed_split -lfftw3f -lfftw3 -pthread
//   /tmp/seed_split [calls=300] [a=0] [b=1]
//
// Prints medians and p10 [us] over calls timed one by one in blocks of 10, the variants
// interleaved block by block, and for the 2-thread calls (Pool trace hook) the pool passes
// per call and, per call (medians): the loop thread's shares, the worker's, the loop's
// waits at the barriers and the time outside the passes (the serial code).
#include <fwfs/commands_fit.hpp>
#include <fwfs/geometry.hpp>
#include <fwfs/masks.hpp>
#include <fwfs/mirror.hpp>
#include <fwfs/pcured.hpp>
#include <fwfs/pool.hpp>
#include <fwfs/pupil.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <random>
#include <vector>

#include "driver.hpp"

using clk = std::chrono::steady_clock;


struct Pass {
  double caller, worker, wait;  // [us]
};
static std::vector<Pass>* g_trace = nullptr;
static void hook(int shares, std::int64_t, const std::int64_t* s, const std::int64_t* e) {
  if (!g_trace || shares != 2) return;
  const std::int64_t end = std::max(e[0], e[1]);
  g_trace->push_back({1e-3 * double(e[0] - s[0]), 1e-3 * double(e[1] - s[1]),
                      1e-3 * double(std::max<std::int64_t>(0, end - e[0]))});
}

struct Variant {
  const char* name;
  std::function<void()> run;
  bool traced;
  std::vector<double> t;
  std::vector<std::vector<Pass>> traces;
};

static void report(const char* stage, std::vector<Variant>& vs) {
  std::printf("%s\n", stage);
  for (auto& v : vs) {
    std::printf("  %-28s median %7.1f us  p10 %7.1f us", v.name, pct(v.t, 0.5), pct(v.t, 0.1));
    if (v.traced && !v.traces.empty()) {
      std::vector<double> sc, sw, sx, rest;
      for (std::size_t i = 0; i < v.traces.size(); ++i) {
        double a = 0, b = 0, d = 0;
        for (const auto& p : v.traces[i]) a += p.caller, b += p.worker, d += p.wait;
        sc.push_back(a), sw.push_back(b), sx.push_back(d), rest.push_back(v.t[i] - a - d);
      }
      std::printf("\n    %zu passes a call; per call [us]: loop shares %.1f, worker shares %.1f, loop waits %.1f, "
                  "outside the passes (serial) %.1f", v.traces.front().size(), pct(sc, 0.5), pct(sw, 0.5), pct(sx, 0.5),
                  pct(rest, 0.5));
      if (std::getenv("SEED_SPLIT_PASSES"))  // each pass: medians of the loop's share, the worker's, the wait
        for (std::size_t k = 0; k < v.traces.front().size(); ++k) {
          std::vector<double> a, b, w;
          for (const auto& t : v.traces)
            if (t.size() > k) a.push_back(t[k].caller), b.push_back(t[k].worker), w.push_back(t[k].wait);
          std::printf("\n      pass %zu: loop %.1f, worker %.1f, wait %.1f us", k, pct(a, 0.5), pct(b, 0.5), pct(w, 0.5));
        }
    }
    std::printf("\n");
  }
  if (vs.size() >= 2)
    std::printf("  speedup 1 thread / 2 threads: median %.2f, p10 %.2f\n", pct(vs[0].t, 0.5) / pct(vs[1].t, 0.5),
                pct(vs[0].t, 0.1) / pct(vs[1].t, 0.1));
}

static void time_all(std::vector<Variant>& vs, int calls) {
  const int block = 10;
  for (auto& v : vs) v.run();  // warm
  for (int done = 0; done < calls; done += block)
    for (auto& v : vs)
      for (int k = 0; k < block; ++k) {
        std::vector<Pass> tr;
        if (v.traced) g_trace = &tr;
        const auto t0 = clk::now();
        v.run();
        v.t.push_back(std::chrono::duration<double, std::micro>(clk::now() - t0).count());
        g_trace = nullptr;
        if (v.traced) v.traces.push_back(std::move(tr));
      }
}

int main(int argc, char** argv) {
  const int calls = argc > 1 ? std::atoi(argv[1]) : 300;
  const int cpu_a = argc > 2 ? std::atoi(argv[2]) : 0;
  const int cpu_b = argc > 3 ? std::atoi(argv[3]) : 1;
  pin_self(cpu_a);
  const int n = 160, D = 74;
  const std::size_t nn = std::size_t(n) * n;
  fwfs::Pool pool(2, {cpu_b}), serial(2, {cpu_b});
  serial.set_serial(true);
  fwfs::pool_trace_hook() = &hook;

  const auto pd = fwfs::disc_pupil(n, D);
  std::vector<float> pupil(pd.begin(), pd.end());
  const auto masks = fwfs::sample(fwfs::masks::pyramid(n, n / 4), n);
  const fwfs::FriedDM<float> dm(D, n, pupil.data());
  fwfs::ImageGeometry<float> geo(n, pupil.data(), masks.images, masks.slope_x, masks.slope_y);
  const int rows = geo.rows();
  const std::size_t box = std::size_t(rows) * geo.cols();
  std::vector<int> valid(box, 0);
  for (int p : geo.box_pupil_pixels()) valid[static_cast<std::size_t>(p)] = 1;
  std::vector<double> taps(9);
  for (int t = 0; t < 9; ++t) taps[t] = t == 4 ? 1.0 : -0.1 / (1 + std::abs(t - 4));
  fwfs::PCuReD<float> pc1(rows, valid, dm.active(), taps, taps, 2), pc2(rows, valid, dm.active(), taps, taps, 2),
      pcs(rows, valid, dm.active(), taps, taps, 2);
  pc2.set_pool(&pool), pcs.set_pool(&serial);
  std::mt19937 rng(1);
  std::uniform_real_distribution<double> u(0.5, 1.5);
  std::vector<float> frame(nn), sx(box), sy(box), rx(box, 0.01f), ry(box, -0.01f), c(dm.actuators());
  for (auto& v : frame) v = float(u(rng));
  std::vector<double> partials(geo.slope_partials());
  std::printf("seed: %d x %d slope maps, %zu pupil pixels, %d actuators, PCuReD 2 x 2 domains, 9 taps\n", rows, rows,
              geo.pupil_pixels(), dm.actuators());

  auto seed = [&](const fwfs::Pool* p, fwfs::PCuReD<float>& pc) {
    geo.slopes(frame.data(), sx.data(), sy.data(), p, partials.data(), rx.data(), ry.data());
    pc.reconstruct(sx.data(), sy.data(), c.data());
  };
  {
    std::vector<Variant> vs;
    vs.push_back({"1 thread", [&] { seed(nullptr, pc1); }, false, {}, {}});
    vs.push_back({"pool of 2", [&] { seed(&pool, pc2); }, true, {}, {}});
    vs.push_back({"pool of 2, serial", [&] { seed(&serial, pcs); }, false, {}, {}});
    time_all(vs, calls);
    report("seed stage (slopes with the reference subtracted, PCuReD):", vs);
  }
  {
    std::vector<Variant> vs;
    vs.push_back({"1 thread", [&] { geo.slopes(frame.data(), sx.data(), sy.data(), nullptr, partials.data(), rx.data(), ry.data()); }, false, {}, {}});
    vs.push_back({"pool of 2", [&] { geo.slopes(frame.data(), sx.data(), sy.data(), &pool, partials.data(), rx.data(), ry.data()); }, true, {}, {}});
    time_all(vs, calls);
    report("slopes alone:", vs);
  }
  {
    std::vector<Variant> vs;
    vs.push_back({"1 thread", [&] { pc1.reconstruct(sx.data(), sy.data(), c.data()); }, false, {}, {}});
    vs.push_back({"pool of 2", [&] { pc2.reconstruct(sx.data(), sy.data(), c.data()); }, true, {}, {}});
    time_all(vs, calls);
    report("PCuReD alone:", vs);
  }
  // the commands fit (float32 solve, the pipeline's)
  {
    fwfs::CommandsFit<float, float> fit(dm, 0.3);
    std::normal_distribution<double> g;
    std::vector<float> phi(nn), phi0(nn), c0(dm.actuators()), out(dm.actuators());
    for (std::size_t i = 0; i < nn; ++i) {
      const double y = double(i / n), x = double(i % n);
      phi0[i] = float(3 * std::sin(0.05 * x) * std::cos(0.03 * y));
      phi[i] = float(phi0[i] + 2 * std::sin(0.11 * x + 0.07 * y) + 0.1 * g(rng));
    }
    for (auto& v : c0) v = float(g(rng));
    std::vector<Variant> vs;
    vs.push_back({"1 thread", [&] { fit.fit(phi.data(), phi0.data(), c0.data(), out.data(), nullptr); }, false, {}, {}});
    vs.push_back({"pool of 2", [&] { fit.fit(phi.data(), phi0.data(), c0.data(), out.data(), &pool); }, true, {}, {}});
    vs.push_back({"pool of 2, serial", [&] { fit.fit(phi.data(), phi0.data(), c0.data(), out.data(), &serial); }, false, {}, {}});
    time_all(vs, calls);
    std::printf("commands fit: %d actuators, L %zu entries in %zu supernodes\n", dm.actuators(), fit.factor_entries(),
                fit.supernodes());
    report("commands fit (float32 solve):", vs);
  }
  return 0;
}
