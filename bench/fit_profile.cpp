// bench/fit_profile.cpp -- the commands fit at the ELT case (N = 160, 74 x 74
// subapertures, 4453 actuators, float32 pipeline) in its precisions: the solve in double
// (CommandsFit<float, double>), in float (<float, float>), and in float with 1 and 2 steps
// of iterative refinement in double; timed interleaved in blocks of calls, on one thread
// and on a pool of 2 (the same object, the pool's serial switch between blocks); prints
// medians and p10 [us] and each variant's error against the double solve.
//
//   g++ -O3 -std=c++17 -I cpp/include -I /usr/include/eigen3 bench/fit_profile.cpp \
//       -o /tmp/fit_profile -lfftw3f -lfftw3 -pthread
//   /tmp/fit_profile [calls=400] [threads=2]
#include <fwfs/commands_fit.hpp>
#include <fwfs/mirror.hpp>
#include <fwfs/pool.hpp>
#include <fwfs/pupil.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <random>
#include <vector>

#include "driver.hpp"

using clk = std::chrono::steady_clock;


int main(int argc, char** argv) {
  const int calls = argc > 1 ? std::atoi(argv[1]) : 400;
  const int threads = argc > 2 ? std::atoi(argv[2]) : 2;
  const int n = 160, D = 74;
  const auto pd = fwfs::disc_pupil(n, D);
  std::vector<float> pupil(pd.begin(), pd.end());
  const fwfs::FriedDM<float> dm(D, n, pupil.data());
  const double prior = 0.3;
  fwfs::CommandsFit<float, double> fd(dm, prior);
  fwfs::CommandsFit<float, float> ff(dm, prior), fr1(dm, prior, 1), fr2(dm, prior, 2);
  const int na = dm.actuators();
  std::printf("ELT fit: %d actuators, L %zu entries in %zu supernodes, H_P^T %zu entries\n", na,
              fd.factor_entries(), fd.supernodes(), fd.influence_entries());
  std::mt19937 rng(1);
  std::normal_distribution<double> g;
  // an increment of a few radians (NOPE's phase minus the seed's), smooth plus noise
  std::vector<float> phi(n * n), phi0(n * n), c0(na), c(na);
  for (int i = 0; i < n * n; ++i) {
    const double y = i / n, x = i % n;
    phi0[i] = float(3 * std::sin(0.05 * x) * std::cos(0.03 * y));
    phi[i] = float(phi0[i] + 2 * std::sin(0.11 * x + 0.07 * y) + 0.1 * g(rng));
  }
  for (auto& v : c0) v = float(g(rng));
  fwfs::Pool pool(threads);
  struct Variant {
    const char* name;
    std::function<void(const fwfs::Pool*)> run;
    std::vector<double> t1, t2;
    std::vector<float> out;
  };
  std::vector<Variant> vs;
  vs.push_back({"double", [&](const fwfs::Pool* p) { fd.fit(phi.data(), phi0.data(), c0.data(), c.data(), p); }, {}, {}, {}});
  vs.push_back({"float", [&](const fwfs::Pool* p) { ff.fit(phi.data(), phi0.data(), c0.data(), c.data(), p); }, {}, {}, {}});
  vs.push_back({"float+1 refinement", [&](const fwfs::Pool* p) { fr1.fit(phi.data(), phi0.data(), c0.data(), c.data(), p); }, {}, {}, {}});
  vs.push_back({"float+2 refinements", [&](const fwfs::Pool* p) { fr2.fit(phi.data(), phi0.data(), c0.data(), c.data(), p); }, {}, {}, {}});
  for (auto& v : vs) {
    v.run(nullptr);
    v.out.assign(c.begin(), c.end());
  }
  const int block = 20;
  for (int done = 0; done < calls; done += block)
    for (auto& v : vs)
      for (int serial = 0; serial < (threads > 1 ? 2 : 1); ++serial) {
        pool.set_serial(serial == 0);
        for (int k = 0; k < block; ++k) {
          const auto a = clk::now();
          v.run(&pool);
          const double us = std::chrono::duration<double, std::micro>(clk::now() - a).count();
          (serial == 0 ? v.t1 : v.t2).push_back(us);
        }
      }
  double big = 0;
  for (int a = 0; a < na; ++a) big = std::max(big, std::abs(double(vs[0].out[a]) - double(c0[a])));
  std::printf("%-22s %12s %12s %8s %s\n", "solve", "1 thread", "2 threads", "speedup", "max |c - c_double| / max |c - c0|");
  for (auto& v : vs) {
    double err = 0;
    for (int a = 0; a < na; ++a) err = std::max(err, std::abs(double(v.out[a]) - double(vs[0].out[a])));
    const double m1 = pct(v.t1, 0.5), m2 = threads > 1 ? pct(v.t2, 0.5) : 0;
    std::printf("%-22s %7.1f [%5.1f] %7.1f [%5.1f] %8.2f %.2g\n", v.name, m1, pct(v.t1, 0.1), m2,
                threads > 1 ? pct(v.t2, 0.1) : 0.0, threads > 1 ? m1 / m2 : 0.0, err / big);
  }
  std::printf("medians relative to double on 1 thread:");
  for (auto& v : vs) std::printf(" %s %.2f;", v.name, pct(v.t1, 0.5) / pct(vs[0].t1, 0.5));
  std::printf("\n");
  return 0;
}
