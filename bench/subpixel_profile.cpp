// bench/subpixel_profile.cpp -- where the sub-pixel phase model's time goes (docs/spec.md
// 4.12): its four calls per NOPE iteration (set_point, residual, adjoint_on_support,
// derivative), a NOPE iteration on it and on the detector model (Nope<Sensor>, per
// iteration (t(20) - t(2)) / 18), and the 2-D transforms the model's 2-D path runs,
// timed alone; float32, N = 32, D = 16, m = 2, the 4-sided pyramid (one channel, the
// separable path) and, with a third argument, a 3-sided pyramid (the 2-D path). Every
// row is timed in blocks of calls interleaved with the others (the machine is shared);
// medians of the blocks' per-call times.
//
//   g++ -O3 -std=c++17 -I cpp/include -I /usr/include/eigen3 bench/subpixel_profile.cpp
//       -o /tmp/subpixel_profile -lfftw3f -lfftw3 -lfftw3f_threads -lfftw3_threads -pthread
//   (one command line)
//   /tmp/subpixel_profile [blocks=200] [calls=50] [sided=4]
#include <fwfs/fwfs.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <complex>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <string>
#include <utility>
#include <vector>

#include "driver.hpp"

using clk = std::chrono::steady_clock;


int main(int argc, char** argv) {
  const int blocks = argc > 1 ? std::atoi(argv[1]) : 200;
  const int calls = argc > 2 ? std::atoi(argv[2]) : 50;
  const int sided = argc > 3 ? std::atoi(argv[3]) : 4;
  using T = float;
  using C = std::complex<T>;
  const int n = 32, m = 2, d = 16;
  const auto fine64 = fwfs::disc_pupil(m * n, m * d);
  const auto det64 = fwfs::disc_pupil(n, d);
  std::vector<T> fine(fine64.begin(), fine64.end()), det(det64.begin(), det64.end());
  fwfs::FftOptions opt;
  opt.planner = fwfs::Planner::Estimate;
  const auto spec = sided == 4 ? fwfs::masks::pyramid(n, n / 4.0) : fwfs::masks::n_sided_pyramid(n, sided, n / 4.0, fwfs::pi / 3);
  fwfs::Sensor<T> s(n, det.data(), fwfs::sample(spec, n), nullptr, opt);
  fwfs::FriedDM<T> dm(d, m * n, fine.data());
  fwfs::FriedDM<T> det_dm(d, n, det.data());
  fwfs::SubpixelModel<T> model(dm, s, m, fine.data(), 0.01);
  std::printf("N = %d, D = %d, m = %d, %d-sided pyramid, float32; SubpixelModel separable: %s\n", n, d, m, sided,
              model.separable() ? "yes" : "no");
  const int na = static_cast<int>(dm.actuators());
  std::vector<T> c(na), h(na), g(na), frame(n * n), r(n * n), out(na);
  for (int a = 0; a < na; ++a) c[a] = T(0.3 * std::sin(0.7 * a)), h[a] = T(std::cos(1.3 * a));
  model.set_point(c.data());
  model.frame(frame.data());
  for (int i = 0; i < n * n; ++i) frame[i] *= T(1.0 + 0.05 * std::sin(0.37 * i));
  model.set_prior_centre(c.data());
  fwfs::NopeOptions o2, o20;
  o2.iterations = 2, o20.iterations = 20;
  fwfs::Nope<fwfs::SubpixelModel<T>> sub2(model, o2), sub20(model, o20);
  // the detector model: NOPE on the detector sensor in phase space (the pipeline's)
  std::vector<T> phi0(n * n, T(0)), sframe(n * n), pout(n * n);
  s.set_phase(phi0.data());
  s.intensity(sframe.data());
  for (int i = 0; i < n * n; ++i) sframe[i] *= T(1.0 + 0.05 * std::sin(0.37 * i));
  fwfs::Nope<fwfs::Sensor<T>> det2(s, o2), det20(s, o20);
  // the 2-D path's transforms alone
  fwfs::Fft2<T> fft(n, n, opt);
  int r0 = n, r1 = 0, c0 = n, c1 = 0;
  for (int y = 0; y < n; ++y)
    for (int x = 0; x < n; ++x)
      if (det[y * n + x] > 0) r0 = std::min(r0, y), r1 = std::max(r1, y + 1), c0 = std::min(c0, x), c1 = std::max(c1, x + 1);
  fwfs::PrunedFft2<T> pruned(n, r0, r1, c0, c1, opt);
  fwfs::AlignedBuffer<C> in(n * n), o(n * n), ramp(n * n);
  for (int i = 0; i < n * n; ++i) in[i] = C(0), o[i] = C(T(0.01) * i, T(1)), ramp[i] = C(1, 0);
  for (int y = r0; y < r1; ++y)
    for (int x = c0; x < c1; ++x) in[y * n + x] = C(T(std::cos(0.1 * (y + x))), T(0.5));

  std::vector<std::pair<std::string, std::function<void()>>> rows = {
      {"set_point", [&] { model.set_point(c.data()); }},
      {"residual", [&] { model.residual(frame.data(), r.data()); }},
      {"adjoint_on_support", [&] { model.adjoint_on_support(r.data(), g.data()); }},
      {"derivative", [&] { model.derivative(h.data(), r.data()); }},
      {"subpixel NOPE, 2 iterations", [&] { sub2.reconstruct(frame.data(), c.data(), out.data()); }},
      {"subpixel NOPE, 20 iterations", [&] { sub20.reconstruct(frame.data(), c.data(), out.data()); }},
      {"detector NOPE, 2 iterations", [&] { det2.reconstruct(sframe.data(), nullptr, pout.data()); }},
      {"detector NOPE, 20 iterations", [&] { det20.reconstruct(sframe.data(), nullptr, pout.data()); }},
      {"2-D pruned forward (box columns) x 1", [&] { pruned.forward(in.data(), o.data(), ramp.data()); }},
      {"2-D pruned inverse (box rows) x 1", [&] { pruned.backward_rows(o.data()); }},
      {"2-D full inverse x 1", [&] { fft.backward(o.data()); }},
      {"2-D full forward x 1", [&] { fft.forward(o.data()); }},
  };
  std::vector<std::vector<double>> t(rows.size());
  for (int b = 0; b < blocks; ++b)
    for (std::size_t k = 0; k < rows.size(); ++k) {
      const auto a = clk::now();
      for (int i = 0; i < calls; ++i) rows[k].second();
      t[k].push_back(std::chrono::duration<double, std::micro>(clk::now() - a).count() / calls);
    }
  for (std::size_t k = 0; k < rows.size(); ++k) std::printf("%-40s %8.2f us\n", rows[k].first.c_str(), median(t[k]));
  const double sub = (median(t[5]) - median(t[4])) / 18, dt = (median(t[7]) - median(t[6])) / 18;
  std::printf("per NOPE iteration: subpixel %.2f us, detector %.2f us, ratio %.2f\n", sub, dt, sub / dt);
  std::printf("model calls per iteration (set_point + residual + adjoint + derivative): %.2f us\n",
              median(t[0]) + median(t[1]) + median(t[2]) + median(t[3]));
  return 0;
}
