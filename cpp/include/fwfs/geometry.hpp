// fwfs/geometry.hpp -- where the pupil images of a separated-image sensor lie on the
// detector, and the pupils-only slope maps of a frame (docs/spec.md section 5).
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

#include "masks.hpp"
#include "pool.hpp"
#include "reduce.hpp"

namespace fwfs {

/// Pupil-image geometry of a sensor whose images are separated (4-sided pyramid with
/// 2a >= D, two roofs, Bi-O edge, ...). The pupil's bounding box (rows x cols) is
/// copied to each image offset; images must be integer offsets, lie inside the
/// detector (no wrap-around) and not overlap, else the constructor throws
/// std::invalid_argument saying which images and why.
template <class T>
class ImageGeometry {
 public:
  ImageGeometry(int n, const T* pupil, const std::vector<ImageOffset>& images,
                const std::vector<double>& slope_x = {}, const std::vector<double>& slope_y = {})
      : n_(n) {
    if (images.empty()) throw std::invalid_argument("images: this sensor has no separated pupil images");
    int r0 = n, r1 = -1, c0 = n, c1 = -1;
    for (int y = 0; y < n; ++y)
      for (int x = 0; x < n; ++x)
        if (pupil[static_cast<std::size_t>(y) * n + x] > 0) {
          r0 = std::min(r0, y), r1 = std::max(r1, y), c0 = std::min(c0, x), c1 = std::max(c1, x);
        }
    if (r1 < 0) throw std::invalid_argument("pupil: has no pixel > 0");
    row0_ = r0, col0_ = c0, rows_ = r1 - r0 + 1, cols_ = c1 - c0 + 1;
    for (int y = 0; y < rows_; ++y)
      for (int x = 0; x < cols_; ++x)
        if (pupil[static_cast<std::size_t>(y + r0) * n + (x + c0)] > 0) inside_.push_back(y * cols_ + x);
    for (std::size_t i = 0; i < images.size(); ++i) {
      const auto& o = images[i];
      const int dy = static_cast<int>(std::lround(o.dy)), dx = static_cast<int>(std::lround(o.dx));
      const std::string name = "image " + std::to_string(i) + " at offset (dy, dx) = (" + std::to_string(o.dy) +
                               ", " + std::to_string(o.dx) + ") pixels";
      if (std::abs(o.dy - dy) > 1e-9 || std::abs(o.dx - dx) > 1e-9)
        throw std::invalid_argument("images: " + name + " is not a whole number of pixels");
      const int top = r0 + dy, left = c0 + dx;
      if (top < 0 || left < 0 || top + rows_ > n || left + cols_ > n)
        throw std::invalid_argument("images: " + name + " would wrap around the " + std::to_string(n) + " x " +
                                    std::to_string(n) + " detector (needs offset + D/2 <= N/2)");
      corners_.push_back({top, left});
    }
    for (std::size_t i = 0; i < corners_.size(); ++i)
      for (std::size_t j = i + 1; j < corners_.size(); ++j)
        if (std::abs(corners_[i].row - corners_[j].row) < rows_ && std::abs(corners_[i].col - corners_[j].col) < cols_)
          throw std::invalid_argument("images: pupil images " + std::to_string(i) + " and " + std::to_string(j) +
                                      " overlap; separated images need offsets that differ by at least the pupil "
                                      "size (" + std::to_string(rows_) + " x " + std::to_string(cols_) + " pixels)");
    if (!slope_x.empty() || !slope_y.empty()) {
      if (slope_x.size() != images.size() || slope_y.size() != images.size())
        throw std::invalid_argument("slope_x, slope_y: need one coefficient per image");
      slope_x_.assign(slope_x.begin(), slope_x.end());
      slope_y_.assign(slope_y.begin(), slope_y.end());
    }
    for (const Corner& c : corners_) corner_off_.push_back(static_cast<std::size_t>(c.row) * n_ + c.col);
    in_mask_.assign(static_cast<std::size_t>(rows_) * cols_, Bits(0));
    for (int p : inside_) {
      pixel_off_.push_back(static_cast<std::size_t>(p / cols_) * n_ + static_cast<std::size_t>(p % cols_));
      in_mask_[static_cast<std::size_t>(p)] = ~Bits(0);
    }
    sum_.assign(inside_.size(), 0.0);
  }

  struct Corner {
    int row, col;  ///< top-left pixel of a pupil image on the detector
  };

  int n() const noexcept { return n_; }          ///< the frame's grid [pixels]
  int rows() const noexcept { return rows_; }   ///< pupil bounding-box height [pixels]
  int cols() const noexcept { return cols_; }   ///< pupil bounding-box width [pixels]
  int pupil_row() const noexcept { return row0_; }
  int pupil_col() const noexcept { return col0_; }
  const std::vector<Corner>& corners() const noexcept { return corners_; }
  std::size_t pupil_pixels() const noexcept { return inside_.size(); }
  /// The pupil's pixels inside the box (row-major indices into the rows() x cols() maps).
  const std::vector<int>& box_pupil_pixels() const noexcept { return inside_; }
  bool has_slopes() const noexcept { return !slope_x_.empty(); }

  /// Slope maps sx, sy (rows() x cols(), row-major, 0 outside the pupil):
  /// sx(p) = sum_i slope_x[i] I_i(p) / m, with I_i the frame in image i and
  /// m the mean over pupil pixels of sum_i I_i (the mean pupil intensity of the frame).
  /// Returns false, with zero maps, when m <= 0 or is not finite. No allocation.
  /// m's sum runs over blocks of detail::kSumBlock pupil pixels, each over independent
  /// partial sums (fwfs/reduce.hpp), the blocks added in order: the same bits as
  /// slopes(frame, sx, sy, pool, partials) with any pool.
  bool slopes(const T* frame, T* sx, T* sy) const {
    if (!has_slopes()) throw std::logic_error("slopes: this sensor has no slope signal");
    const std::size_t m = inside_.size();
    const double total = detail::blocked_sum(
        m, [&](std::size_t b, std::size_t e) { gather(frame, sx, sy, b, e); },
        [&](std::size_t k) { return sum_[k]; });
    return finish(total, sx, sy, nullptr, nullptr, nullptr);
  }

  /// slopes() split over a pool (null: serially), and, when ref_x and ref_y are given
  /// (rows() x cols() each), the reference subtracted over the whole box (sx = slope -
  /// ref_x, 0 - ref_x outside the pupil). partials: slope_partials() doubles, the
  /// block sums. The same bits with any pool or none; has_slopes() must be true (not
  /// checked: the real-time form). Returns false, with zero maps (no reference
  /// subtracted), as slopes() does. No allocation, nothing thrown.
  bool slopes(const T* frame, T* sx, T* sy, const Pool* pool, double* partials, const T* ref_x = nullptr,
              const T* ref_y = nullptr) const noexcept {
    const std::size_t m = inside_.size();
    const double total = detail::parallel_blocked_sum(
        pool, m, partials, [&](std::size_t b, std::size_t e) { gather(frame, sx, sy, b, e); },
        [&](std::size_t k) { return sum_[k]; });
    return finish(total, sx, sy, pool, ref_x, ref_y);
  }

  /// The doubles slopes(frame, sx, sy, pool, partials) needs for its partial sums.
  std::size_t slope_partials() const noexcept { return detail::sum_blocks(inside_.size()); }

 private:
  // pupil pixels [b, e) of inside_: the slopes' numerators into sx, sy at their box
  // pixel and each pixel's sum over the images into sum_ (summed by the caller)
  void gather(const T* frame, T* sx, T* sy, std::size_t b, std::size_t e) const noexcept {
    const std::size_t images = corner_off_.size();
    for (std::size_t k = b; k < e; ++k) {
      const std::size_t q = pixel_off_[k];
      double s = 0, gx = 0, gy = 0;
      for (std::size_t i = 0; i < images; ++i) {
        const T v = frame[corner_off_[i] + q];
        s += v, gx += slope_x_[i] * v, gy += slope_y_[i] * v;
      }
      sum_[k] = s;
      const std::size_t p = static_cast<std::size_t>(inside_[k]);
      sx[p] = static_cast<T>(gx), sy[p] = static_cast<T>(gy);
    }
  }

  // the maps divided by the mean intensity (and the reference subtracted), the box
  // pixels outside the pupil set to 0 (- the reference) by a mask on the bits; false
  // and zero maps when the mean is not > 0 or not finite
  bool finish(double total, T* sx, T* sy, const Pool* pool, const T* ref_x, const T* ref_y) const noexcept {
    const std::size_t box = static_cast<std::size_t>(rows_) * cols_;
    const double mean = total / static_cast<double>(inside_.size());
    const bool ok = mean > 0 && std::isfinite(mean);
    const T inv = ok ? static_cast<T>(1.0 / mean) : T(0);
    const Bits* mask = in_mask_.data();
    detail::parallel_for(pool, box, kFinishGrain, [&](std::size_t b, std::size_t e, int) {
      if (!ok) {
        for (std::size_t i = b; i < e; ++i) sx[i] = sy[i] = T(0);
        return;
      }
      for (std::size_t i = b; i < e; ++i) {
        const T x = sx[i] * inv, y = sy[i] * inv;  // outside the pupil: any value, masked to +0
        Bits bx, by;
        std::memcpy(&bx, &x, sizeof(T));
        std::memcpy(&by, &y, sizeof(T));
        bx &= mask[i], by &= mask[i];
        std::memcpy(sx + i, &bx, sizeof(T));
        std::memcpy(sy + i, &by, sizeof(T));
      }
      if (ref_x)
        for (std::size_t i = b; i < e; ++i) sx[i] -= ref_x[i], sy[i] -= ref_y[i];
    });
    return ok;
  }

  using Bits = std::conditional_t<sizeof(T) == 4, std::uint32_t, std::uint64_t>;
  static_assert(sizeof(Bits) == sizeof(T), "ImageGeometry: T must be float or double");
  static constexpr std::size_t kFinishGrain = 512;  // box pixels per block of finish()'s split

  int n_;
  int row0_ = 0, col0_ = 0, rows_ = 0, cols_ = 0;
  std::vector<int> inside_;
  std::vector<Corner> corners_;
  std::vector<double> slope_x_, slope_y_;
  // the slopes' tables: each image's top-left pixel on the detector (flat index), each
  // pupil pixel's offset from it, all ones on the box's pupil pixels (else 0), and the
  // per-pixel intensity sums of one call (mutable scratch: one slopes() call at a time)
  std::vector<std::size_t> corner_off_, pixel_off_;
  std::vector<Bits> in_mask_;
  mutable std::vector<double> sum_;
};

}  // namespace fwfs
