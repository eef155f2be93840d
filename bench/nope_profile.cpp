// bench/nope_profile.cpp -- one NOPE iteration at N = 160, D = 74 (float32, 4-sided
// pyramid, one channel) against six of FFTW's best-plan 160^2 transforms, timed
// interleaved in blocks of calls, single thread or on a pool of 2; a driver for perf.
//
//   g++ -O3 -std=c++17 -I cpp/include -I /usr/include/eigen3 bench/nope_profile.cpp \
//       -o /tmp/nope_profile -lfftw3f -lfftw3 -lfftw3f_threads -lfftw3_threads -pthread
//   /tmp/nope_profile [calls=400] [threads=1] [loop=0]
// loop != 0: runs 3-iteration calls for `loop` seconds (for perf record). With threads
// > 1 it also prints the pool's barriers per iteration (fwfs::Pool::barriers) and the
// share of the calls' time the calling thread waited at them (barrier_wait_ns). On one
// thread it also times the same calls with the sensor's transform hooks off
// (Sensor::set_transform_hooks(false): the pointwise work in passes of its own), in
// blocks interleaved with the others: the hooks' A/B on the same plans.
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


int main(int argc, char** argv) {
  const int calls = argc > 1 ? std::atoi(argv[1]) : 400;
  const int threads = argc > 2 ? std::atoi(argv[2]) : 1;
  const double loop = argc > 3 ? std::atof(argv[3]) : 0.0;
  const int n = 160;
  const auto pupil_d = fwfs::disc_pupil(n, 74);
  std::vector<float> pupil(pupil_d.begin(), pupil_d.end());
  const auto masks = fwfs::sample(fwfs::masks::pyramid(n, n / 4), n);
  fwfs::Pool pool(threads);
  fwfs::Sensor<float> sensor(n, pupil.data(), masks, nullptr, {}, threads > 1 ? &pool : nullptr);
  std::mt19937 rng(0);
  std::normal_distribution<float> nd(0.f, 0.1f);
  std::vector<float> phi(n * n), frame(n * n), out(n * n);
  for (int i = 0; i < n * n; ++i) phi[i] = nd(rng) * pupil[i];
  sensor.set_phase(phi.data());
  sensor.intensity(frame.data());
  fwfs::NopeOptions o1, o3;
  o1.iterations = 1, o3.iterations = 3;
  fwfs::Nope<fwfs::Sensor<float>> nope1(sensor, o1), nope3(sensor, o3);
  fwfs::FftwReference<float> best(n);
  if (loop > 0) {
    const auto t0 = clk::now();
    while (std::chrono::duration<double>(clk::now() - t0).count() < loop) nope3.reconstruct(frame.data(), nullptr, out.data());
    return 0;
  }
  std::vector<double> t1, t3, t6, u1, u3;  // u: the sensor's transform hooks off (Sensor::set_transform_hooks)
  double wait3 = 0, busy3 = 0;  // barrier waits inside the 3-iteration calls, and their time [us]
  const int block = 10;
  const bool ab = sensor.transform_hooks();  // A/B: hooks off and on, interleaved
  for (int b = 0; b < calls / block; ++b) {
    if (ab) {
      sensor.set_transform_hooks(false);
      for (int i = 0; i < block; ++i) {
        auto a = clk::now();
        nope1.reconstruct(frame.data(), nullptr, out.data());
        u1.push_back(std::chrono::duration<double, std::micro>(clk::now() - a).count());
      }
      for (int i = 0; i < block; ++i) {
        auto a = clk::now();
        nope3.reconstruct(frame.data(), nullptr, out.data());
        u3.push_back(std::chrono::duration<double, std::micro>(clk::now() - a).count());
      }
      sensor.set_transform_hooks(true);
    }
    for (int i = 0; i < block; ++i) {
      auto a = clk::now();
      nope1.reconstruct(frame.data(), nullptr, out.data());
      t1.push_back(std::chrono::duration<double, std::micro>(clk::now() - a).count());
    }
    for (int i = 0; i < block; ++i) {
      const auto w0 = pool.barrier_wait_ns();
      auto a = clk::now();
      nope3.reconstruct(frame.data(), nullptr, out.data());
      t3.push_back(std::chrono::duration<double, std::micro>(clk::now() - a).count());
      wait3 += 1e-3 * double(pool.barrier_wait_ns() - w0), busy3 += t3.back();
    }
    for (int i = 0; i < block; ++i) {
      auto a = clk::now();
      for (int k = 0; k < 3; ++k) best.forward(), best.backward();
      t6.push_back(std::chrono::duration<double, std::micro>(clk::now() - a).count());
    }
  }
  const auto b0 = pool.barriers();
  nope1.reconstruct(frame.data(), nullptr, out.data());
  const auto b1 = pool.barriers();
  nope3.reconstruct(frame.data(), nullptr, out.data());
  const auto b3 = pool.barriers();
  if (threads > 1)
    std::printf("barriers: %llu per 1-iteration call, %llu per 3-iteration call, %.1f per iteration; "
                "the caller waited at them %.1f %% of the 3-iteration calls' time\n",
                static_cast<unsigned long long>(b1 - b0), static_cast<unsigned long long>(b3 - b1),
                double((b3 - b1) - (b1 - b0)) / 2, 100 * wait3 / busy3);
  const double m1 = median(t1), m3 = median(t3), m6 = median(t6);
  if (ab)
    std::printf("hooks off: 1-it %.1f us, 3-it %.1f us, iteration %.1f us, ratio %.3f (the same plans, interleaved)\n",
                median(u1), median(u3), (median(u3) - median(u1)) / 2, (median(u3) - median(u1)) / 2 / m6);
  std::printf("threads %d: 1-it %.1f us, 3-it %.1f us, iteration %.1f us, six best %.1f us, ratio %.3f\n", threads, m1,
              m3, (m3 - m1) / 2, m6, (m3 - m1) / 2 / m6);
  return 0;
}
