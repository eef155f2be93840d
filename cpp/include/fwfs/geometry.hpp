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
    row_run_.assign(static_cast<std::size_t>(rows_) + 1, 0);
    for (std::size_t k = 0; k < inside_.size(); ++k) {
      const int p = inside_[k], y = p / cols_, x = p % cols_;
      in_mask_[static_cast<std::size_t>(p)] = ~Bits(0);
      if (!runs_.empty() && runs_.back().p0 + runs_.back().len == static_cast<std::size_t>(p) &&
          (p % cols_) != 0) {
        ++runs_.back().len;
      } else {
        runs_.push_back({k, 1, static_cast<std::size_t>(p),
                         static_cast<std::size_t>(y) * n_ + static_cast<std::size_t>(x)});
      }
      row_run_[static_cast<std::size_t>(y) + 1] = runs_.size();
    }
    for (std::size_t r = 1; r <= static_cast<std::size_t>(rows_); ++r) row_run_[r] = std::max(row_run_[r], row_run_[r - 1]);
    sum_.assign(inside_.size(), 0.0), gx_.assign(inside_.size(), 0.0), gy_.assign(inside_.size(), 0.0);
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
  /// m's sum runs over blocks of kRowBlock box rows, each over independent partial sums
  /// (fwfs/reduce.hpp), the blocks added in order: the same bits as
  /// slopes(frame, sx, sy, pool, partials) with any pool.
  bool slopes(const T* frame, T* sx, T* sy) const {
    if (!has_slopes()) throw std::logic_error("slopes: this sensor has no slope signal");
    double total = 0;
    for (std::size_t blk = 0, blocks = slope_partials(); blk < blocks; ++blk)
      total += gather(frame, sx, sy, blk * kRowBlock, std::min<std::size_t>(rows_, (blk + 1) * kRowBlock));
    return finish(total, sx, sy, nullptr, nullptr, nullptr);
  }

  /// slopes() split over a pool (null: serially), and, when ref_x and ref_y are given
  /// (rows() x cols() each), the reference subtracted over the whole box (sx = slope -
  /// ref_x, 0 - ref_x outside the pupil). partials: slope_partials() doubles, the
  /// block sums. Both passes split the box's rows in the same blocks, so each share
  /// scales the rows it gathered. The same bits with any pool or none; has_slopes()
  /// must be true (not checked: the real-time form). Returns false, with zero maps (no
  /// reference subtracted), as slopes() does. No allocation, nothing thrown.
  bool slopes(const T* frame, T* sx, T* sy, const Pool* pool, double* partials, const T* ref_x = nullptr,
              const T* ref_y = nullptr) const noexcept {
    detail::parallel_for(pool, static_cast<std::size_t>(rows_), kRowBlock, [&](std::size_t r0, std::size_t r1, int) {
      for (std::size_t r = r0; r < r1; r += kRowBlock)
        partials[r / kRowBlock] = gather(frame, sx, sy, r, std::min(r1, r + kRowBlock));
    });
    double total = 0;
    for (std::size_t blk = 0, blocks = slope_partials(); blk < blocks; ++blk) total += partials[blk];
    return finish(total, sx, sy, pool, ref_x, ref_y);
  }

  /// The doubles slopes(frame, sx, sy, pool, partials) needs for its partial sums.
  std::size_t slope_partials() const noexcept {
    return (static_cast<std::size_t>(rows_) + kRowBlock - 1) / kRowBlock;
  }

 private:
  static constexpr std::size_t kRowBlock = 8;  // box rows per block of the mean's sum and of the split

  // box rows [r0, r1): the slopes' numerators into sx, sy at their box pixels, run by
  // run (contiguous pupil pixels of a row: contiguous in every image), each pixel's
  // sum over the images into sum_; returns the rows' sum of sum_ (lane_sum, in order)
  double gather(const T* frame, T* sx, T* sy, std::size_t r0, std::size_t r1) const noexcept {
    const std::size_t images = corner_off_.size();
    double* __restrict s = sum_.data();
    double* __restrict gx = gx_.data();
    double* __restrict gy = gy_.data();
    for (std::size_t u = row_run_[r0]; u < row_run_[r1]; ++u) {
      const Run& run = runs_[u];
      const std::size_t len = run.len;
      double* __restrict sk = s + run.k0;
      double* __restrict ax = gx + run.k0;
      double* __restrict ay = gy + run.k0;
      for (std::size_t t = 0; t < len; ++t) sk[t] = 0, ax[t] = 0, ay[t] = 0;
      for (std::size_t i = 0; i < images; ++i) {  // per pixel, image by image as one sum each
        const T* __restrict f = frame + corner_off_[i] + run.q0;
        const double cx = slope_x_[i], cy = slope_y_[i];
        for (std::size_t t = 0; t < len; ++t) {
          const double v = f[t];
          sk[t] += v, ax[t] += cx * v, ay[t] += cy * v;
        }
      }
      T* __restrict ox = sx + run.p0;
      T* __restrict oy = sy + run.p0;
      for (std::size_t t = 0; t < len; ++t) ox[t] = static_cast<T>(ax[t]), oy[t] = static_cast<T>(ay[t]);
    }
    const std::size_t k0 = runs_.empty() ? 0 : (row_run_[r0] < runs_.size() ? runs_[row_run_[r0]].k0 : inside_.size());
    const std::size_t k1 = row_run_[r1] < runs_.size() ? runs_[row_run_[r1]].k0 : inside_.size();
    return detail::lane_sum(k0, k1, [&](std::size_t k) { return s[k]; });
  }

  // the maps divided by the mean intensity (and the reference subtracted), the box
  // pixels outside the pupil set to 0 (- the reference) by a mask on the bits, split in
  // the gather's row blocks; false and zero maps when the mean is not > 0 or not finite
  bool finish(double total, T* sx, T* sy, const Pool* pool, const T* ref_x, const T* ref_y) const noexcept {
    const std::size_t cols = static_cast<std::size_t>(cols_);
    const double mean = total / static_cast<double>(inside_.size());
    const bool ok = mean > 0 && std::isfinite(mean);
    const T inv = ok ? static_cast<T>(1.0 / mean) : T(0);
    const Bits* mask = in_mask_.data();
    detail::parallel_for(pool, static_cast<std::size_t>(rows_), kRowBlock, [&](std::size_t r0, std::size_t r1, int) {
      const std::size_t b = r0 * cols, e = r1 * cols;
      if (!ok) {
        for (std::size_t i = b; i < e; ++i) sx[i] = sy[i] = T(0);
        return;
      }
      // one map at a time, each a plain vectorisable loop
      for (int map = 0; map < 2; ++map) {
        T* __restrict v = map ? sy : sx;
        const T* __restrict ref = map ? ref_y : ref_x;
        for (std::size_t i = b; i < e; ++i) {
          const T x = v[i] * inv;  // outside the pupil: any value, masked to +0
          Bits bx;
          std::memcpy(&bx, &x, sizeof(T));
          bx &= mask[i];
          std::memcpy(v + i, &bx, sizeof(T));
        }
        if (ref)
          for (std::size_t i = b; i < e; ++i) v[i] -= ref[i];
      }
    });
    return ok;
  }

  using Bits = std::conditional_t<sizeof(T) == 4, std::uint32_t, std::uint64_t>;
  static_assert(sizeof(Bits) == sizeof(T), "ImageGeometry: T must be float or double");

  int n_;
  int row0_ = 0, col0_ = 0, rows_ = 0, cols_ = 0;
  std::vector<int> inside_;
  std::vector<Corner> corners_;
  std::vector<double> slope_x_, slope_y_;
  // the slopes' tables: each image's top-left pixel on the detector (flat index), each
  // pupil pixel's offset from it, all ones on the box's pupil pixels (else 0), and the
  // per-pixel intensity sums of one call (mutable scratch: one slopes() call at a time)
  // a run: pupil pixels [k0, k0 + len) of inside_, contiguous in a box row, from box
  // pixel p0, at offset q0 from an image's top-left pixel on the detector
  struct Run { std::size_t k0, len, p0, q0; };
  std::vector<std::size_t> corner_off_;
  std::vector<Run> runs_;
  std::vector<std::size_t> row_run_;  // box row r's runs: [row_run_[r], row_run_[r + 1])
  std::vector<Bits> in_mask_;
  mutable std::vector<double> sum_, gx_, gy_;  // per pupil pixel: sum over the images, x and y numerators
};

}  // namespace fwfs
