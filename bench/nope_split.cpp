// bench/nope_split.cpp -- where a NOPE iteration's time goes on 2 cores (N = 160, D = 74,
// float32, 4-sided pyramid, one channel): the physical floor of the split and each pool
// pass's work and wait. The loop thread is pinned to CPU a, the worker to CPU b.
//
//   g++ -O3 -std=c++17 -DFWFS_POOL_TRACE -I cpp/include -I /usr/include/eigen3 \
//       bench/nope_split.cpp -o /tmp/nope_split -lfftw3f -lfftw3 -lfftw3f_threads -lfftw3_threads -pthread
//   /tmp/nope_split [calls=300] [a=0] [b=1]
//
// Prints, medians over blocks of calls interleaved:
//  (a) the floor: a 160^2 forward + backward pair on 1 thread (the core's Fft2, and FFTW's
//      best plan), the core's pair split over the pool of 2, two independent 1-thread
//      pairs side by side (one per core: the most 2 cores can do), and the cross-core
//      hand-off: a 160^2 complex float array (200 KB) written in row bands by the two
//      shares and read back in column bands (the transpose of a 2-D split: a quarter of
//      the array comes from the other core's cache each way), against the same reads of
//      bands each share wrote itself; and one core reading the whole array the other
//      core wrote (the 200 KB hand-off of a serial stage).
//  (b) NOPE: 3-iteration calls on 1 thread, on the pool of 2, and serially on the pool's
//      plans; per pool pass of a 2-thread call (Pool trace hook): the loop thread's share,
//      the worker's share, the worker's start after the job was published, and the loop
//      thread's wait for the worker, medians over calls, and their sums per call.
#include <fwfs/masks.hpp>
#include <fwfs/nope.hpp>
#include <fwfs/pupil.hpp>
#include <fwfs/sensor.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <random>
#include <vector>

#include "driver.hpp"

using clk = std::chrono::steady_clock;
using C = std::complex<float>;

static double us(clk::time_point a) { return std::chrono::duration<double, std::micro>(clk::now() - a).count(); }

// ---- the trace of one call's pool passes ----
struct Pass {
  double caller, worker, start, wait;  // [us]
};
static std::vector<Pass>* g_trace = nullptr;
static void hook(int shares, std::int64_t published, const std::int64_t* s, const std::int64_t* e) {
  if (!g_trace || shares != 2) return;
  const std::int64_t end = std::max(e[0], e[1]);
  g_trace->push_back({1e-3 * double(e[0] - s[0]), 1e-3 * double(e[1] - s[1]), 1e-3 * double(s[1] - published),
                      1e-3 * double(std::max<std::int64_t>(0, end - e[0]))});
}

// per pass k of the traced calls: medians of the loop's share, the worker's, its start and
// the loop's wait; and the medians over calls of their per-call sums
static void summarise(const std::vector<std::vector<Pass>>& traces, const std::vector<double>& calls, bool each) {
  const std::size_t passes = traces.empty() ? 0 : traces.front().size();
  if (each) std::printf("    per pass, medians over calls [us]: loop share / worker share / worker start / loop wait\n");
  for (std::size_t k = 0; each && k < passes; ++k) {
    std::vector<double> c, w, st, wt;
    for (const auto& t : traces)
      if (t.size() == passes) c.push_back(t[k].caller), w.push_back(t[k].worker), st.push_back(t[k].start), wt.push_back(t[k].wait);
    std::printf("    %3zu %7.2f %7.2f %6.2f %6.2f\n", k, median(c), median(w), median(st), median(wt));
  }
  std::vector<double> sc, sw, ss, sx, rest;
  for (std::size_t i = 0; i < traces.size(); ++i) {
    double a = 0, b = 0, c = 0, d = 0;
    for (const auto& p : traces[i]) a += p.caller, b += p.worker, c += p.start, d += p.wait;
    sc.push_back(a), sw.push_back(b), ss.push_back(c), sx.push_back(d), rest.push_back(calls[i] - a - d);
  }
  std::printf("    %zu pool passes per call; per call, medians [us]: loop shares %.1f, worker shares %.1f, worker starts "
              "%.1f, loop waits %.1f, outside the passes (serial code) %.1f\n",
              passes, median(sc), median(sw), median(ss), median(sx), median(rest));
}

int main(int argc, char** argv) {
  const int calls = argc > 1 ? std::atoi(argv[1]) : 300;
  const int cpu_a = argc > 2 ? std::atoi(argv[2]) : 0;
  const int cpu_b = argc > 3 ? std::atoi(argv[3]) : 1;
  const bool each = std::getenv("NOPE_SPLIT_PASSES") != nullptr;  // print every pass's row
  pin_self(cpu_a);
  const int n = 160;
  const std::size_t nn = std::size_t(n) * n;
  fwfs::Pool pool(2, {cpu_b});
  const int block = 10, blocks = std::max(1, calls / block);
  fwfs::pool_trace_hook() = &hook;

  // ---- (a) the floor ----
  {
    fwfs::FftOptions opt;
    fwfs::Fft2<float> f1(n, n, opt), f2(n, n, opt, &pool);
    fwfs::FftwReference<float> best(n);
    fwfs::AlignedBuffer<C> x1(nn), x2(nn), y1(nn), y2(nn), h(nn);
    std::vector<double> t1, t2, t2s, tb, tind, tcross, tlocal, tread_other, tread_own;
    if (std::getenv("NOPE_SPLIT_PLANS"))
      std::printf("1-thread plans:\n%s\npool plans:\n%s\n", f1.description().c_str(), f2.description().c_str());
    struct Ind {
      const fwfs::Fft2<float>* f;
      C* buf[2];
    } ind{&f1, {y1.data(), y2.data()}};
    auto ind_job = [&](std::size_t b, std::size_t, int) { ind.f->forward(ind.buf[b]), ind.f->backward(ind.buf[b]); };
    // the hand-off: row bands written, column bands read (transpose), or the same
    // column bands written and read by their own share (local)
    float* hv = reinterpret_cast<float*>(h.data());
    volatile float sink = 0;
    float val = 1.0f;
    auto write_rows = [&](std::size_t b, std::size_t e, int) {
      for (std::size_t r = b; r < e; ++r)
        for (int c = 0; c < 2 * n; ++c) hv[r * 2 * n + c] = val + float(c);
    };
    auto write_cols = [&](std::size_t b, std::size_t e, int) {
      for (int r = 0; r < n; ++r)
        for (std::size_t c = 2 * b; c < 2 * e; ++c) hv[r * 2 * n + c] = val + float(c);
    };
    auto read_cols = [&](std::size_t b, std::size_t e, int) {  // 16 independent sums: bound by the loads
      float acc[16] = {};
      for (int r = 0; r < n; ++r)
        for (std::size_t c = 2 * b; c + 16 <= 2 * e; c += 16)
          for (int j = 0; j < 16; ++j) acc[j] += hv[r * 2 * n + c + j];
      float t = 0;
      for (float a : acc) t += a;
      sink = sink + t;
    };
    auto write_all = [&](std::size_t, std::size_t, int s) {
      if (s == 1) write_rows(0, n, 1);
    };
    auto write_all_self = [&](std::size_t, std::size_t, int s) {
      if (s == 0) write_rows(0, n, 0);
    };
    auto read_all = [&](std::size_t, std::size_t, int s) {
      if (s == 0) read_cols(0, n, 0);
    };
    // the cores alone and side by side: one pair on CPU a alone, on CPU b alone, on both;
    // and a loop of dependent FMAs on registers (no memory: a shared physical core or
    // time taken by the hypervisor shows here too)
    std::vector<double> ta, tbb, tab, fa, fb, fab;
    int who = 0;  // 1: share 0 only, 2: share 1 only, 3: both
    auto pair_job = [&](std::size_t b, std::size_t, int) {
      if (who & (1 << b)) ind.f->forward(ind.buf[b]), ind.f->backward(ind.buf[b]);
    };
    volatile double fsink = 0;
    auto fma_job = [&](std::size_t b, std::size_t, int) {
      if (!(who & (1 << b))) return;
      double v[64];  // 64 independent chains: bound by the FMA ports' throughput, not latency
      for (int j = 0; j < 64; ++j) v[j] = 1 + 0.01 * j;
      for (int i = 0; i < 2500; ++i)
        for (double& x : v) x = x * 0.999999 + 1e-7;
      fsink = fsink + v[0] + v[7];
    };
    auto steal = [] {  // the hypervisor's steal time so far [ticks], /proc/stat
      std::FILE* f = std::fopen("/proc/stat", "r");
      unsigned long long u[8] = {};
      if (f) {
        if (std::fscanf(f, "cpu %llu %llu %llu %llu %llu %llu %llu %llu", u, u + 1, u + 2, u + 3, u + 4, u + 5, u + 6,
                        u + 7) != 8)
          u[7] = 0;
        std::fclose(f);
      }
      return u[7];
    };
    const auto steal0 = steal();
    const auto w0 = clk::now();
    std::vector<Pass> side;  // the shares of the side-by-side pairs, each timed on its own thread
    side.reserve(std::size_t(2 * blocks * block) + 8);
    for (int b = 0; b < 2 * blocks; ++b)
      for (int mode : {1, 2, 3})
        for (int i = 0; i < block; ++i) {
          who = mode;
          if (mode == 3) g_trace = &side;
          auto a = clk::now();
          pool.for_each(2, 1, pair_job);
          (mode == 1 ? ta : mode == 2 ? tbb : tab).push_back(us(a));
          g_trace = nullptr;
          a = clk::now();
          pool.for_each(2, 1, fma_job);
          (mode == 1 ? fa : mode == 2 ? fb : fab).push_back(us(a));
        }
    std::vector<double> s0, s1;
    for (const auto& p : side) s0.push_back(p.caller), s1.push_back(p.worker);
    std::printf("(a0) one 1-thread pair on CPU %d alone %.1f (p10 %.1f), on CPU %d alone %.1f (p10 %.1f), one on each "
                "side by side %.1f (p10 %.1f; the pair on CPU %d %.1f, on CPU %d %.1f) [us]; 160 k FMAs in 64 chains: %.1f / %.1f / side by side %.1f; steal %llu "
                "ticks in %.1f s\n",
                cpu_a, median(ta), pct(ta, .1), cpu_b, median(tbb), pct(tbb, .1), median(tab), pct(tab, .1), cpu_a,
                median(s0), cpu_b, median(s1), median(fa),
                median(fb), median(fab), steal() - steal0, std::chrono::duration<double>(clk::now() - w0).count());
    std::vector<std::vector<Pass>> ftraces;
    std::vector<Pass> ftrace;
    ftrace.reserve(16);
    for (int b = 0; b < 2 * blocks; ++b) {
      for (int i = 0; i < block; ++i) {
        auto a = clk::now();
        f1.forward(x1.data()), f1.backward(x1.data());
        t1.push_back(us(a));
      }
      for (int i = 0; i < block; ++i) {
        ftrace.clear();
        g_trace = &ftrace;
        auto a = clk::now();
        f2.forward(x2.data()), f2.backward(x2.data());
        t2.push_back(us(a));
        g_trace = nullptr;
        ftraces.push_back(ftrace);
      }
      for (int i = 0; i < block; ++i) {
        auto a = clk::now();
        best.forward(), best.backward();
        tb.push_back(us(a));
      }
      pool.set_serial(true);
      for (int i = 0; i < block; ++i) {
        auto a = clk::now();
        f2.forward(x2.data()), f2.backward(x2.data());
        t2s.push_back(us(a));
      }
      pool.set_serial(false);
      for (int i = 0; i < block; ++i) {
        auto a = clk::now();
        pool.for_each(2, 1, ind_job);
        tind.push_back(us(a));
      }
      for (int i = 0; i < block; ++i) {
        val += 1;
        pool.for_each(std::size_t(n), 1, write_rows);
        auto a = clk::now();
        pool.for_each(std::size_t(n), std::size_t(8), read_cols);
        tcross.push_back(us(a));
        val += 1;
        pool.for_each(std::size_t(n), std::size_t(8), write_cols);
        a = clk::now();
        pool.for_each(std::size_t(n), std::size_t(8), read_cols);
        tlocal.push_back(us(a));
        val += 1;
        pool.for_each(2, 1, write_all);
        a = clk::now();
        pool.for_each(2, 1, read_all);
        tread_other.push_back(us(a));
        val += 1;
        pool.for_each(2, 1, write_all_self);
        a = clk::now();
        pool.for_each(2, 1, read_all);
        tread_own.push_back(us(a));
      }
    }
    std::printf("(a) 160^2 forward+backward pair [us, median (p10)]: core 1 thread %.1f (%.1f), FFTW best %.1f (%.1f), "
                "core on the pool of 2 %.1f (%.1f): split speedup %.2f; the pool's plans run serially %.1f (%.1f); two independent 1-thread pairs side by side %.1f "
                "(%.1f) for both\n",
                median(t1), pct(t1, .1), median(tb), pct(tb, .1), median(t2), pct(t2, .1), median(t1) / median(t2),
                median(t2s), pct(t2s, .1), median(tind), pct(tind, .1));
    summarise(ftraces, t2, true);
    std::printf("    hand-off (pool pass incl. dispatch) [us]: column bands after row bands by the other share %.2f "
                "(p10 %.2f), column bands written by the same share %.2f (p10 %.2f): +%.2f per transpose; one core "
                "reading 200 KB the other wrote %.2f, that it wrote itself %.2f: +%.2f\n",
                median(tcross), pct(tcross, .1), median(tlocal), pct(tlocal, .1), median(tcross) - median(tlocal),
                median(tread_other), median(tread_own), median(tread_other) - median(tread_own));
  }

  // ---- (b) NOPE ----
  const auto pupil_d = fwfs::disc_pupil(n, 74);
  std::vector<float> pupil(pupil_d.begin(), pupil_d.end());
  const auto masks = fwfs::sample(fwfs::masks::pyramid(n, n / 4), n);
  fwfs::Sensor<float> s1(n, pupil.data(), masks, nullptr, {}, nullptr);
  fwfs::Sensor<float> s2(n, pupil.data(), masks, nullptr, {}, &pool);
  std::mt19937 rng(0);
  std::normal_distribution<float> nd(0.f, 0.1f);
  std::vector<float> phi(nn), frame(nn), out(nn);
  for (std::size_t i = 0; i < nn; ++i) phi[i] = nd(rng) * pupil[i];
  s1.set_phase(phi.data());
  s1.intensity(frame.data());
  fwfs::NopeOptions o3;
  o3.iterations = 3;
  fwfs::Nope<fwfs::Sensor<float>> n1(s1, o3), n2(s2, o3);
  fwfs::FftwReference<float> best(n);
  std::vector<double> t1, t2, ts, t6;
  std::vector<std::vector<Pass>> traces;
  std::vector<Pass> trace;
  trace.reserve(256);
  for (int b = 0; b < blocks; ++b) {
    for (int i = 0; i < block; ++i) {
      auto a = clk::now();
      n1.reconstruct(frame.data(), nullptr, out.data());
      t1.push_back(us(a));
    }
    for (int i = 0; i < block; ++i) {
      trace.clear();
      g_trace = &trace;
      auto a = clk::now();
      n2.reconstruct(frame.data(), nullptr, out.data());
      t2.push_back(us(a));
      g_trace = nullptr;
      traces.push_back(trace);
    }
    pool.set_serial(true);
    for (int i = 0; i < block; ++i) {
      auto a = clk::now();
      n2.reconstruct(frame.data(), nullptr, out.data());
      ts.push_back(us(a));
    }
    pool.set_serial(false);
    for (int i = 0; i < block; ++i) {
      auto a = clk::now();
      for (int k = 0; k < 3; ++k) best.forward(), best.backward();
      t6.push_back(us(a));
    }
  }
  std::printf("(b) NOPE 3 iterations [us, median (p10)]: 1 thread %.1f (%.1f), pool of 2 %.1f (%.1f), pool plans serial "
              "%.1f (%.1f); six best-plan transforms %.1f: 1 thread / 3 x six = %.3f; speedup 2 threads %.2f\n",
              median(t1), pct(t1, .1), median(t2), pct(t2, .1), median(ts), pct(ts, .1), median(t6),
              median(t1) / (3 * median(t6)), median(t1) / median(t2));
  summarise(traces, t2, each);
  return 0;
}
