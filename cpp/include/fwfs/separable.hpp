// fwfs/separable.hpp -- what the models that run a separable mask as 1-D passes share
// (fine_model.hpp, subpixel_model.hpp; docs/spec.md 4.11, 4.12): the factoring of a
// sampled mask M(ky, kx) = a(ky) b(kx), checked on the stored values to rounding, and the
// lifetime of a set of 1-D passes (destroyed under the planner lock).
#pragma once

#include <array>
#include <complex>
#include <cstddef>
#include <cmath>
#include <limits>
#include <mutex>
#include <string>
#include <vector>

#include "fft.hpp"

namespace fwfs::detail {

/// M (n x n, row-major, as stored) = a(ky) b(kx) to rounding? Then a, b (n each, in
/// double from the stored values: a(ky) = M(ky, q), b(kx) = M(p, kx) / M(p, q) at the
/// largest |M(p, q)|) and true; false otherwise (a, b then unspecified). Each stored
/// value is rounded once to T (relative eps_T; the product of two over a third carries
/// ~3 such roundings, 16 eps_T allowed), and the sampled phase psi(k) itself was
/// evaluated in double with an error ~ eps_64 |psi|, |psi| growing with the frequency:
/// up to ~2 pi n / 4 for the pyramid (measured 0.5 n eps_64 for n = 32 ... 320; 4 n
/// eps_64 allowed). A non-separable mask misses this by O(1).
template <class T>
bool separable_factors(const std::complex<T>* M, int n, std::vector<std::complex<double>>& a,
                       std::vector<std::complex<double>>& b) {
  const auto nn = static_cast<std::size_t>(n) * n;
  std::size_t piv = 0;
  double big = 0;
  for (std::size_t i = 0; i < nn; ++i)
    if (std::abs(M[i]) > big) big = std::abs(M[i]), piv = i;
  if (!(big > 0)) return false;
  const int p = static_cast<int>(piv / n), q = static_cast<int>(piv % n);
  a.assign(static_cast<std::size_t>(n), {});
  b.assign(static_cast<std::size_t>(n), {});
  const std::complex<double> mpq(M[piv]);
  for (int k = 0; k < n; ++k)
    a[k] = std::complex<double>(M[static_cast<std::size_t>(k) * n + q]),
    b[k] = std::complex<double>(M[static_cast<std::size_t>(p) * n + k]) / mpq;
  const double tol =
      (16.0 * std::numeric_limits<T>::epsilon() + 4.0 * n * std::numeric_limits<double>::epsilon()) * big;
  for (int y = 0; y < n; ++y)
    for (int x = 0; x < n; ++x)
      if (std::abs(std::complex<double>(M[static_cast<std::size_t>(y) * n + x]) - a[y] * b[x]) > tol) return false;
  return true;
}

/// K 1-D passes (fft.hpp's Pass), planned by their owner, destroyed under the planner lock.
template <class T, std::size_t K>
struct PassSet {
  std::array<Pass<T>, K> pass;
  std::string description() const {
    std::string d;
    for (const auto& p : pass) d += p.description();
    return d;
  }
  ~PassSet() {
    std::lock_guard<std::mutex> lock(planner_mutex());
    for (auto& p : pass) p.destroy();
  }
};

}  // namespace fwfs::detail
