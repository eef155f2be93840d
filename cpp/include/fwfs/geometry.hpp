// fwfs/geometry.hpp -- where the pupil images of a separated-image sensor lie on the
// detector, and the pupils-only slope maps of a frame (docs/spec.md section 5).
#pragma once

#include <cmath>
#include <cstddef>
#include <stdexcept>
#include <string>
#include <vector>

#include "masks.hpp"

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
  bool slopes(const T* frame, T* sx, T* sy) const {
    if (!has_slopes()) throw std::logic_error("slopes: this sensor has no slope signal");
    const std::size_t box = static_cast<std::size_t>(rows_) * cols_;
    for (std::size_t i = 0; i < box; ++i) sx[i] = sy[i] = T(0);
    double total = 0;
    for (int p : inside_) {
      double s = 0, gx = 0, gy = 0;
      for (std::size_t i = 0; i < corners_.size(); ++i) {
        const T v = frame[pixel(i, p)];
        s += v, gx += slope_x_[i] * v, gy += slope_y_[i] * v;
      }
      total += s;
      sx[p] = static_cast<T>(gx), sy[p] = static_cast<T>(gy);
    }
    const double mean = total / static_cast<double>(inside_.size());
    if (!(mean > 0) || !std::isfinite(mean)) {
      for (std::size_t i = 0; i < box; ++i) sx[i] = sy[i] = T(0);
      return false;
    }
    const T inv = static_cast<T>(1.0 / mean);
    for (int p : inside_) sx[p] *= inv, sy[p] *= inv;
    return true;
  }

 private:
  std::size_t pixel(std::size_t image, int p) const noexcept {
    const int y = p / cols_, x = p % cols_;
    return static_cast<std::size_t>(corners_[image].row + y) * n_ + (corners_[image].col + x);
  }
  int n_;
  int row0_ = 0, col0_ = 0, rows_ = 0, cols_ = 0;
  std::vector<int> inside_;
  std::vector<Corner> corners_;
  std::vector<double> slope_x_, slope_y_;
};

}  // namespace fwfs
