// fwfs/pupil.hpp -- pupil masks on the detector-sampled grid.
#pragma once

#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

namespace fwfs {

/// Disc pupil of diameter d [pixels] on an n x n grid, centred at ((n-1)/2, (n-1)/2),
/// with an optional central obstruction (fraction of d, in [0, 1)). A pixel is inside
/// when its centre's distance r from the pupil centre obeys obstruction d/2 <= r <= d/2.
/// Row-major n*n values, 1 inside, 0 outside.
inline std::vector<double> disc_pupil(int n, double d, double obstruction = 0.0) {
  if (n < 2) throw std::invalid_argument("disc_pupil: N must be an integer >= 2, got " + std::to_string(n));
  if (!(std::isfinite(d) && d > 0 && d <= n))
    throw std::invalid_argument("disc_pupil: D must be in (0, N] pixels, got D=" + std::to_string(d) +
                                " for N=" + std::to_string(n));
  if (!(std::isfinite(obstruction) && obstruction >= 0 && obstruction < 1))
    throw std::invalid_argument("disc_pupil: obstruction must be in [0, 1), got " + std::to_string(obstruction));
  std::vector<double> p(static_cast<std::size_t>(n) * n, 0.0);
  const double c = 0.5 * (n - 1), ro = 0.5 * d, ri = 0.5 * d * obstruction;
  for (int y = 0; y < n; ++y)
    for (int x = 0; x < n; ++x) {
      const double r = std::hypot(y - c, x - c);
      if (r <= ro && (obstruction == 0.0 || r >= ri)) p[static_cast<std::size_t>(y) * n + x] = 1.0;
    }
  return p;
}

}  // namespace fwfs
