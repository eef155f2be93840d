// A 4-sided pyramid sensor in single precision: one detector frame, one derivative
// and one adjoint, then the two checks a user relies on (flux conservation and the
// adjoint identity <I'h, r> = <h, I'^* r>). Exit status 0 when both hold.
#include <fwfs/fwfs.hpp>

#include <cmath>
#include <cstdio>
#include <random>
#include <vector>

int main() {
  const int n = 128;      // grid [pixels]
  const double d = 56;    // pupil diameter [pixels]
  const double a = 32;    // pupil-image offset [pixels]: 2a >= D, a + D/2 <= N/2

  const std::vector<double> pupil64 = fwfs::disc_pupil(n, d);
  const std::vector<float> pupil(pupil64.begin(), pupil64.end());
  const fwfs::MaskSet masks = fwfs::sample(fwfs::masks::pyramid(n, a), n);
  fwfs::FftOptions fft;   // 1 thread, FFTW_MEASURE
  fwfs::Sensor<float> sensor(n, pupil.data(), masks, nullptr, fft);

  // A smooth phase [rad] and random directions; all buffers belong to the caller.
  std::mt19937 rng(1);
  std::normal_distribution<float> g(0.f, 1.f);
  std::vector<float> phi(n * n), h(n * n), r(n * n), frame(n * n), dI(n * n), adj(n * n);
  for (int y = 0; y < n; ++y)
    for (int x = 0; x < n; ++x) {
      const int i = y * n + x;
      phi[i] = pupil[i] * 0.5f * std::sin(2 * float(fwfs::pi) * x / d) * std::cos(2 * float(fwfs::pi) * y / d);
      h[i] = pupil[i] * g(rng);
      r[i] = g(rng);
    }

  sensor.set_phase(phi.data());   // 1 + n_c FFTs, kept for the three calls below
  sensor.intensity(frame.data());
  sensor.derivative(h.data(), dI.data());
  sensor.adjoint(r.data(), adj.data());

  double flux = 0, chi2 = 0, lhs = 0, rhs = 0, n_dI = 0, n_r = 0;
  for (int i = 0; i < n * n; ++i) {
    flux += frame[i], chi2 += double(pupil[i]) * pupil[i];
    lhs += double(dI[i]) * r[i], rhs += double(h[i]) * adj[i];
    n_dI += double(dI[i]) * dI[i], n_r += double(r[i]) * r[i];
  }
  const double flux_err = std::abs(flux - chi2) / chi2;
  const double adj_err = std::abs(lhs - rhs) / std::sqrt(n_dI * n_r);
  std::printf("pyramid N=%d D=%g: flux %.6f of %.0f (rel. error %.2e), adjoint identity rel. error %.2e\n",
              n, d, flux, chi2, flux_err, adj_err);
  // float32 tolerances: ~1e-7 per operation, growing like log N through the FFTs.
  return (flux_err < 1e-5 && adj_err < 1e-5) ? 0 : 1;
}
