// fwfs/masks.hpp -- the catalogue of Fourier-type focal-plane masks (docs/spec.md section 2).
//
// A mask is a complex transmission M(kx, ky) evaluated at a focal-plane frequency
// (kx, ky) [focal pixels]; on the N x N grid the integer frequencies are numpy's
// fftfreq(N) * N, and one focal pixel is D/N lambda/D for a pupil of D pixels.
// A catalogue entry is a MaskSpec, the analytic form: one or more channels (mask,
// weight) whose intensities add on one detector frame,
// I = sum_c w_c |F^-1(M_c . F(u))|^2, plus the pupil-image geometry of sensors with
// separated images. A MaskSet is the same set sampled on a grid (what a Sensor takes;
// Python's fwfs_rt.MaskSet is the same concept, in centred order).
//
// Masks are kept as functions of continuous frequency so that modulation (docs/spec.md
// section 1) can evaluate M(k + k_m) at non-integer shifts: sample() turns a MaskSpec
// into a MaskSet on the grid, expanding a circular modulation of radius r [focal
// pixels] and n_m points into n_m copies of every channel with weight w_c / n_m.
//
// Image placement: a factor exp(-2 pi i (dx kx + dy ky) / N) in a mask moves its pupil
// image by (dy, dx) [pixels]; so a facet psi = 2 pi/N g.k puts its image at -g.
#pragma once

#include <algorithm>
#include <cmath>
#include <complex>
#include <functional>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

namespace fwfs {

inline constexpr double pi = 3.14159265358979323846;

/// Where one pupil image lies relative to the pupil's own position [pixels].
struct ImageOffset {
  double dy = 0;  ///< rows [pixels]
  double dx = 0;  ///< columns [pixels]
};

/// One channel: complex transmission at a focal frequency (kx, ky) [focal pixels].
struct MaskChannel {
  std::function<std::complex<double>(double kx, double ky)> transmission;
  double weight = 1.0;  ///< weight w_c of this channel's intensity [dimensionless]
};

/// A catalogue entry in analytic form: channels plus the geometry of separated pupil
/// images.
struct MaskSpec {
  std::string name;
  std::vector<MaskChannel> channels;
  /// One entry per separated pupil image; empty when the images overlap or are not
  /// pupil-shaped (flattened pyramid, cone, Zernike, iQuad).
  std::vector<ImageOffset> images;
  /// Slope maps (docs/spec.md section 5): sx = sum_i slope_x[i] I_i / norm, likewise sy.
  /// Empty when the sensor has no two-axis slope signal.
  std::vector<double> slope_x, slope_y;
};

/// A mask set sampled on the N x N grid in FFT order (zero frequency at index 0), with
/// the name and image geometry of the MaskSpec it came from (empty for raw arrays).
struct MaskSet {
  int n = 0;
  std::vector<std::vector<std::complex<double>>> masks;  ///< one n*n row-major array per channel
  std::vector<double> weights;                            ///< one per channel
  std::string name;                                       ///< catalogue name
  std::vector<ImageOffset> images;                        ///< as MaskSpec::images
  std::vector<double> slope_x, slope_y;                   ///< as MaskSpec::slope_x, slope_y
};

/// Former names, kept for source compatibility.
using SampledMasks [[deprecated("renamed fwfs::MaskSet")]] = MaskSet;

/// Integer frequency of FFT-order index i on an n-point axis (numpy fftfreq(n) * n).
inline int fft_frequency(int i, int n) { return i < (n + 1) / 2 ? i : i - n; }

/// Evaluates every channel on the grid; modulation_radius [focal pixels] with
/// modulation_points >= 1 points expands each channel into points channels.
inline MaskSet sample(const MaskSpec& set, int n, double modulation_radius = 0.0,
                      int modulation_points = 0) {
  if (n < 2) throw std::invalid_argument("sample: N must be >= 2, got " + std::to_string(n));
  if (set.channels.empty()) throw std::invalid_argument("sample: mask set '" + set.name + "' has no channel");
  if (!(modulation_radius >= 0.0) || !std::isfinite(modulation_radius))
    throw std::invalid_argument("sample: modulation radius must be finite and >= 0");
  const bool modulated = modulation_radius > 0.0;
  if (modulated && modulation_points < 1)
    throw std::invalid_argument("sample: a modulation radius > 0 needs modulation_points >= 1, got " +
                                std::to_string(modulation_points));
  const int points = modulated ? modulation_points : 1;
  MaskSet out;
  out.n = n;
  out.name = set.name;
  out.images = set.images;
  out.slope_x = set.slope_x;
  out.slope_y = set.slope_y;
  for (int j = 0; j < points; ++j) {
    const double angle = 2.0 * pi * j / points;
    const double sx = modulated ? modulation_radius * std::cos(angle) : 0.0;
    const double sy = modulated ? modulation_radius * std::sin(angle) : 0.0;
    for (const auto& ch : set.channels) {
      std::vector<std::complex<double>> m(static_cast<std::size_t>(n) * n);
      for (int iy = 0; iy < n; ++iy) {
        const double ky = fft_frequency(iy, n) + sy;
        for (int ix = 0; ix < n; ++ix) {
          const double kx = fft_frequency(ix, n) + sx;
          const auto v = ch.transmission(kx, ky);
          if (!std::isfinite(v.real()) || !std::isfinite(v.imag()))
            throw std::invalid_argument("sample: mask '" + set.name + "' is not finite at a grid point");
          m[static_cast<std::size_t>(iy) * n + ix] = v;
        }
      }
      out.masks.push_back(std::move(m));
      out.weights.push_back(ch.weight / points);
    }
  }
  return out;
}

namespace masks {

namespace detail {

inline std::complex<double> phase(double psi) { return {std::cos(psi), std::sin(psi)}; }

/// exp(-2 pi i (dx kx + dy ky)/n): moves a pupil image by (dy, dx) [pixels].
inline std::complex<double> shift(double kx, double ky, ImageOffset o, int n) {
  return phase(-2.0 * pi * (o.dx * kx + o.dy * ky) / n);
}

inline void require(bool ok, const std::string& msg) {
  if (!ok) throw std::invalid_argument(msg);
}

inline void require_n(int n, const char* who) {
  require(n >= 2, std::string(who) + ": N must be >= 2, got " + std::to_string(n));
}

inline void require_pos(double v, const char* who, const char* what) {
  require(std::isfinite(v) && v > 0, std::string(who) + ": " + what + " must be finite and > 0, got " + std::to_string(v));
}

/// A centred-order n x n array (zero frequency at n/2) read at a continuous frequency by
/// bilinear interpolation, clamped at the edges; exact at integer frequencies.
struct CentredArray {
  int n;
  std::shared_ptr<const std::vector<std::complex<double>>> data;
  std::complex<double> operator()(double kx, double ky) const {
    auto at = [&](int y, int x) {
      y = std::clamp(y, 0, n - 1);
      x = std::clamp(x, 0, n - 1);
      return (*data)[static_cast<std::size_t>(y) * n + x];
    };
    const double fy = ky + n / 2, fx = kx + n / 2;
    const double y0 = std::floor(fy), x0 = std::floor(fx);
    const double ty = fy - y0, tx = fx - x0;
    const int iy = static_cast<int>(y0), ix = static_cast<int>(x0);
    if (ty == 0.0 && tx == 0.0) return at(iy, ix);
    return (1 - ty) * ((1 - tx) * at(iy, ix) + tx * at(iy, ix + 1)) +
           ty * ((1 - tx) * at(iy + 1, ix) + tx * at(iy + 1, ix + 1));
  }
};

inline CentredArray centred(int n, std::vector<std::complex<double>> values, const char* who) {
  require(values.size() == static_cast<std::size_t>(n) * n,
          std::string(who) + ": array must have N*N = " + std::to_string(n * n) + " values, got " +
              std::to_string(values.size()));
  for (const auto& v : values)
    require(std::isfinite(v.real()) && std::isfinite(v.imag()), std::string(who) + ": array must be finite");
  return {n, std::make_shared<const std::vector<std::complex<double>>>(std::move(values))};
}

/// The four facets of the 4-sided pyramid psi = 2 pi a/N (|kx| + |ky|), as images and
/// slope coefficients: facet (sy, sx) images at (-a sy, -a sx); sx = right - left.
inline void pyramid_geometry(MaskSpec& s, double a) {
  for (int sy : {-1, 1})
    for (int sx : {-1, 1}) {
      s.images.push_back({-a * sy, -a * sx});
      s.slope_x.push_back(-sx);
      s.slope_y.push_back(-sy);
    }
}

}  // namespace detail

/// 4-sided pyramid, psi = 2 pi a/N (|kx| + |ky|); images at (+-a, +-a) [pixels].
inline MaskSpec pyramid(int n, double a) {
  detail::require_n(n, "pyramid");
  detail::require_pos(a, "pyramid", "offset");
  MaskSpec s;
  s.name = "pyramid";
  s.channels.push_back({[n, a](double kx, double ky) {
                          return detail::phase(2.0 * pi * a / n * (std::abs(kx) + std::abs(ky)));
                        },
                        1.0});
  detail::pyramid_geometry(s, a);
  return s;
}

/// Flattened pyramid: the pyramid formula with a < D/2, so the four images overlap.
inline MaskSpec flattened_pyramid(int n, double a) {
  MaskSpec s = pyramid(n, a);
  s.name = "flattened_pyramid";
  s.images.clear();
  s.slope_x.clear();
  s.slope_y.clear();
  return s;
}

/// n-sided pyramid, psi = 2 pi R/N max_j t(theta0 + 2 pi j/sides) . k; images at radius
/// R [pixels]. sides = 4, theta0 = 45 deg, R = a sqrt(2) is the 4-sided pyramid.
inline MaskSpec n_sided_pyramid(int n, int sides, double radius, double theta0) {
  detail::require_n(n, "n_sided_pyramid");
  detail::require(sides >= 2, "n_sided_pyramid: sides must be >= 2, got " + std::to_string(sides));
  detail::require_pos(radius, "n_sided_pyramid", "radius");
  detail::require(std::isfinite(theta0), "n_sided_pyramid: theta0 must be finite");
  MaskSpec s;
  s.name = sides == 3 ? "three_sided_pyramid" : "n_sided_pyramid";
  std::vector<double> cx(sides), cy(sides);
  for (int j = 0; j < sides; ++j) {
    const double t = theta0 + 2.0 * pi * j / sides;
    cx[j] = std::cos(t);
    cy[j] = std::sin(t);
    s.images.push_back({-radius * cy[j], -radius * cx[j]});
  }
  s.channels.push_back({[n, radius, cx, cy](double kx, double ky) {
                          double m = -1e300;
                          for (std::size_t j = 0; j < cx.size(); ++j) m = std::max(m, cx[j] * kx + cy[j] * ky);
                          return detail::phase(2.0 * pi * radius / n * m);
                        },
                        1.0});
  return s;
}

/// 3-sided pyramid (paper table 1: the max of three planes); theta0 = 60 deg puts one
/// facet along -x as in the paper's piecewise form.
inline MaskSpec three_sided_pyramid(int n, double radius, double theta0 = pi / 3) {
  return n_sided_pyramid(n, 3, radius, theta0);
}

namespace detail {
inline MaskChannel roof_channel(int n, double a, bool along_x, double weight) {
  return {[n, a, along_x](double kx, double ky) {
            return phase(2.0 * pi * a / n * std::abs(along_x ? kx : ky));
          },
          weight};
}
}  // namespace detail

/// x-roof, psi = 2 pi a/N |kx|: two images at (0, +-a); its unseen mode is a tilt.
inline MaskSpec x_roof(int n, double a) {
  detail::require_n(n, "x_roof");
  detail::require_pos(a, "x_roof", "offset");
  MaskSpec s;
  s.name = "x_roof";
  s.channels.push_back(detail::roof_channel(n, a, true, 1.0));
  s.images = {{0, a}, {0, -a}};
  return s;
}

/// y-roof, psi = 2 pi a/N |ky|: two images at (+-a, 0).
inline MaskSpec y_roof(int n, double a) {
  detail::require_n(n, "y_roof");
  detail::require_pos(a, "y_roof", "offset");
  MaskSpec s;
  s.name = "y_roof";
  s.channels.push_back(detail::roof_channel(n, a, false, 1.0));
  s.images = {{a, 0}, {-a, 0}};
  return s;
}

/// Two orthogonal roofs behind a beam splitter: x-roof and y-roof, weight 1/2 each.
inline MaskSpec two_roofs(int n, double a) {
  detail::require_n(n, "two_roofs");
  detail::require_pos(a, "two_roofs", "offset");
  MaskSpec s;
  s.name = "two_roofs";
  s.channels.push_back(detail::roof_channel(n, a, true, 0.5));
  s.channels.push_back(detail::roof_channel(n, a, false, 0.5));
  // As for the pyramid: sx = (image at dx = +a) - (image at dx = -a), likewise sy.
  s.images = {{0, a}, {0, -a}, {a, 0}, {-a, 0}};
  s.slope_x = {1, -1, 0, 0};
  s.slope_y = {0, 0, 1, -1};
  return s;
}

/// Cone, psi = 2 pi R/N |k|: ring-shaped images of radius R [pixels].
inline MaskSpec cone(int n, double radius) {
  detail::require_n(n, "cone");
  detail::require_pos(radius, "cone", "radius");
  MaskSpec s;
  s.name = "cone";
  s.channels.push_back({[n, radius](double kx, double ky) {
                          return detail::phase(2.0 * pi * radius / n * std::hypot(kx, ky));
                        },
                        1.0});
  return s;
}

/// Zernike, psi = delta [rho <= p/2], rho in lambda/D (one focal pixel = D/N lambda/D).
/// The dot is only a few focal pixels across, so a pixel cut by its rim gets the phase
/// delta * f, f the fraction of the pixel's area inside the dot (16 x 16 sub-samples):
/// the mask stays a pure phase mask (flux is conserved) and moves smoothly with
/// modulation. This still samples the dot coarsely; the catalogue therefore asks for
/// N >= 4 D (at least 4 focal pixels per lambda/D, a dot >= 4 pixels across).
inline MaskSpec zernike(int n, double d, double delta = pi / 2, double diameter = 1.06) {
  detail::require_n(n, "zernike");
  detail::require_pos(d, "zernike", "D");
  detail::require(n >= 4 * d, "zernike: needs N >= 4*D (>= 4 focal pixels per lambda/D) to resolve the dot; got N=" +
                                  std::to_string(n) + ", D=" + std::to_string(d));
  detail::require(std::isfinite(delta), "zernike: delta must be finite");
  detail::require_pos(diameter, "zernike", "diameter");
  const double r = 0.5 * diameter * n / d;  // dot radius [focal pixels]
  MaskSpec s;
  s.name = "zernike";
  s.channels.push_back({[r, delta](double kx, double ky) {
                          const double c = std::hypot(kx, ky);
                          if (c >= r + 0.7072) return std::complex<double>(1.0, 0.0);
                          if (c <= r - 0.7072) return detail::phase(delta);
                          constexpr int m = 16;
                          int inside = 0;
                          for (int i = 0; i < m; ++i)
                            for (int j = 0; j < m; ++j) {
                              const double y = ky - 0.5 + (i + 0.5) / m, x = kx - 0.5 + (j + 0.5) / m;
                              inside += (x * x + y * y <= r * r);
                            }
                          return detail::phase(delta * inside / double(m * m));
                        },
                        1.0});
  return s;
}

/// iQuad, psi = pi/2 where kx ky < 0, else 0: one overlapping image (full frame only).
inline MaskSpec iquad(int n) {
  detail::require_n(n, "iquad");
  MaskSpec s;
  s.name = "iquad";
  s.channels.push_back({[](double kx, double ky) { return detail::phase(kx * ky < 0 ? pi / 2 : 0.0); }, 1.0});
  return s;
}

/// Bi-O edge (sharp for width = 0, grey otherwise): intensity transmission T(xi) = 1 for
/// xi < -w, 0 for xi > w, linear between (T(0) = 1/2), xi in lambda/D, w = width
/// [lambda/D]. Four amplitude channels sqrt(T(kx)), sqrt(1-T(kx)), sqrt(T(ky)),
/// sqrt(1-T(ky)), weight 1/2 each, with pupil images at (-a,+a), (-a,-a), (+a,+a),
/// (+a,-a) [pixels]; sx = I_1 - I_2, sy = I_3 - I_4 (over the norm).
inline MaskSpec bio_edge(int n, double d, double a, double width = 0.0) {
  detail::require_n(n, "bio_edge");
  detail::require_pos(d, "bio_edge", "D");
  detail::require_pos(a, "bio_edge", "offset");
  detail::require(std::isfinite(width) && width >= 0, "bio_edge: width must be finite and >= 0");
  const double scale = d / n;  // lambda/D per focal pixel
  auto transmission = [width](double xi) {
    if (width == 0.0) return xi < 0 ? 1.0 : (xi > 0 ? 0.0 : 0.5);
    return std::clamp((width - xi) / (2.0 * width), 0.0, 1.0);
  };
  MaskSpec s;
  s.name = width == 0.0 ? "bio_edge_sharp" : "bio_edge_grey";
  s.images = {{-a, a}, {-a, -a}, {a, a}, {a, -a}};
  s.slope_x = {1, -1, 0, 0};
  s.slope_y = {0, 0, 1, -1};
  for (int c = 0; c < 4; ++c) {
    const ImageOffset o = s.images[c];
    const bool along_x = c < 2, complement = (c % 2) == 1;
    s.channels.push_back({[=](double kx, double ky) {
                            const double t = transmission((along_x ? kx : ky) * scale);
                            return std::sqrt(complement ? 1.0 - t : t) * detail::shift(kx, ky, o, n);
                          },
                          0.5});
  }
  return s;
}

/// Deep (learned) pyramid, M = exp(i psi_pyr + d(k)), d an N x N complex array in
/// centred order (real part: log-amplitude, imaginary part: extra phase [rad]).
inline MaskSpec deep_pyramid(int n, double a, std::vector<std::complex<double>> d_centred) {
  MaskSpec s = pyramid(n, a);
  s.name = "deep_pyramid";
  auto d = detail::centred(n, std::move(d_centred), "deep_pyramid");
  s.channels[0].transmission = [n, a, d](double kx, double ky) {
    return std::exp(std::complex<double>(0.0, 2.0 * pi * a / n * (std::abs(kx) + std::abs(ky))) + d(kx, ky));
  };
  return s;
}

/// Custom masks: N x N complex arrays in centred order with weights (a measured or
/// manufactured element, an SLM pattern). Between grid points (modulation) the arrays
/// are read by bilinear interpolation.
inline MaskSpec custom(int n, std::vector<std::vector<std::complex<double>>> arrays, std::vector<double> weights) {
  detail::require_n(n, "custom");
  detail::require(!arrays.empty(), "custom: needs at least one mask array");
  detail::require(weights.size() == arrays.size(), "custom: needs one weight per mask array");
  MaskSpec s;
  s.name = "custom";
  for (std::size_t c = 0; c < arrays.size(); ++c) {
    detail::require(std::isfinite(weights[c]), "custom: weights must be finite");
    auto m = detail::centred(n, std::move(arrays[c]), "custom");
    s.channels.push_back({[m](double kx, double ky) { return m(kx, ky); }, weights[c]});
  }
  return s;
}

}  // namespace masks
}  // namespace fwfs
