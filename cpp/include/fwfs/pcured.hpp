// fwfs/pcured.hpp -- PCuReD: preprocessed cumulative reconstructor with domain
// decomposition (Shatokhina, Obereder, Ramlau 2013; docs/spec.md section 5).
//
// Input: the pupils-only slope maps sx, sy of a separated-image sensor on its n x n
// subaperture grid (one subaperture per pupil pixel of the slope maps), reference
// subtracted. Output: commands on the active actuators of the Fried mirror whose
// (n+1) x (n+1) corners surround those subapertures.
//
// 1. Preprocessing (row- and column-wise, along pupil chords): dx(i, j) = sum_k hx_k
//    sx(i, j + k), dy(i, j) = sum_k hy_k sy(i + k, j), taps of odd length centred on
//    k = 0, only valid subapertures counted, summed in T in tap order (float for a float
//    pipeline: its slopes are float already, and the 9-tap sums' rounding, ~1e-6 of
//    the slopes' scale, is far below the reconstruction's error; the cumulative sums,
//    means and commands below are summed in double). The taps turn pyramid slopes into
//    Shack-Hartmann-like Fried differences dx = ((c[i][j+1] - c[i][j]) + (c[i+1][j+1] -
//    c[i+1][j])) / 2 (and dy likewise); fwfs_rt.PCuReD derives or calibrates them.
// 2. CuReD on each of d x d sub-domains. In Fried geometry the two diagonal
//    combinations are exact actuator differences: a = dx + dy = c[i+1][j+1] - c[i][j] and
//    b = dx - dy = c[i][j+1] - c[i+1][j]. First pass: cumulative sums of a along every
//    down-right diagonal line of actuators (one segment per unbroken run), then each
//    segment is connected to the already-placed line two steps before it (the same
//    sub-lattice) by the mean mismatch of the b differences linking them (a second,
//    backward sweep places segments with no link behind them). Second pass: the same
//    with b along the down-left lines and a linking. Each pass's two sub-lattices
//    (i + j even and odd: the unseen waffle mode separates them) get zero mean; the two
//    passes are averaged.
// 3. Domains share their boundary actuators: domains are placed in raster order, each
//    shifted so that its shared actuators match, on average, those already placed;
//    shared actuators take the mean. Piston is removed at the end.
// Everything is O(n_a) and runs in buffers made at construction.
//
// Row-global preprocessing (docs/spec.md section 9.2), set by set_row_operators() (dense)
// or set_row_operators_packed() (the calibration file's form) in place of the taps: each x-chord (subaperture row i) gets its differences dx(i, :) as a
// dense linear function of the rows i - w .. i + w of sx and sy, each y-chord (column j)
// its dy(:, j) from the columns j - w .. j + w of sx and sy; only valid subapertures are
// read and written. The operators are fitted elsewhere (fwfs_rt.PCuReD, least squares
// on training phases); here they are packed per chord (valid outputs x valid inputs)
// and applied as one small dense product per chord, O(w n^3) for n chords of n pixels,
// in T (float: half the memory traffic of double; its rounding, ~1e-7 relative, is far
// below the reconstruction's error).
//
// Every mean (a segment's mismatch over its links, a sub-lattice's mean, a domain's
// shift, the piston) is a sum over independent partial sums in a fixed order
// (detail::lane_sum, fwfs/reduce.hpp): a plain running sum is a chain of dependent adds,
// and these chains were most of the time.
//
// Speed: which actuators a step, a link, an anchor or a mean touches depends only on the
// geometry (valid subapertures, domains), never on the slopes. The constructor runs the
// algorithm once (reconstruct_reference(), the readable definition) and records every
// arithmetic step it takes as flat index lists grouped by kind (links by sign, emits by
// sub-lattice, merges by the passes that placed the actuator); reconstruct() replays
// them: the preprocessing as masked, zero-padded rows filtered over contiguous lanes,
// the walks along the lines row by row over the domain's box (the steps into one row are
// independent), straight loops over the op lists, no branch on the geometry. The replay
// makes the same floating-point operations on the same operands, so its commands equal
// the reference's bit for bit (tests/cpp compares them).
// reconstruct() never throws and returns a PCuReDStatus: slopes with NaN/inf on a valid
// subaperture, or a non-finite result, leave the commands untouched (the replay writes
// into an owned buffer, copied out only when every command is finite).
#pragma once

#include <algorithm>
#include <cstdint>
#include <cmath>
#include <cstddef>
#include <cstring>
#include <type_traits>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

#include "pool.hpp"
#include "reduce.hpp"

namespace fwfs {

/// How a PCuReD::reconstruct() call ended (the style of NopeStatus and PipelineStatus).
enum class PCuReDStatus : int {
  Ok = 0,                ///< commands written
  NonFiniteSlopes = 1,   ///< sx or sy had NaN/inf on a valid subaperture: commands untouched
  NonFiniteResult = 2,   ///< a command would not be finite in T: commands untouched
};

inline const char* to_string(PCuReDStatus s) noexcept {
  switch (s) {
    case PCuReDStatus::Ok: return "ok";
    case PCuReDStatus::NonFiniteSlopes: return "non_finite_slopes";
    case PCuReDStatus::NonFiniteResult: return "non_finite_result";
  }
  return "unknown";
}

template <class T>
class PCuReD {
 public:
  /// n: subapertures across; valid: n*n flags (row-major); active: indices i (n+1) + j of
  /// the mirror's active actuators (FriedDM::active); taps: odd lengths; domains: per axis.
  PCuReD(int n, const std::vector<int>& valid, const std::vector<int>& active, std::vector<double> taps_x,
         std::vector<double> taps_y, int domains = 1)
      : n_(n), k_(n + 1), valid_(valid), active_(active), hx_(std::move(taps_x)), hy_(std::move(taps_y)) {
    if (n < 2) throw std::invalid_argument("n: needs at least 2 subapertures across");
    if (valid_.size() != static_cast<std::size_t>(n) * n) throw std::invalid_argument("valid: needs n*n flags");
    if (hx_.size() % 2 == 0 || hy_.size() % 2 == 0) throw std::invalid_argument("taps: lengths must be odd");
    if (domains < 1 || domains > n) throw std::invalid_argument("domains: must be in [1, n]");
    for (int a : active_)
      if (a < 0 || a >= k_ * k_) throw std::invalid_argument("active: index outside the actuator grid");
    for (int d = 0; d <= domains; ++d) cuts_.push_back(d * n / domains);
    const std::size_t nn = static_cast<std::size_t>(n) * n, kk = static_cast<std::size_t>(k_) * k_;
    dx_.assign(nn, T(0)), dy_.assign(nn, T(0));
    for (double h : hx_) htx_.push_back(static_cast<T>(h));
    for (double h : hy_) hty_.push_back(static_cast<T>(h));
    ref_terms_.assign(kk, 0), ref_par_[0].assign(kk, 0), ref_par_[1].assign(kk, 0);
    seg_.assign(kk, 0), val_.assign(kk, 0), seg_off_.assign(kk, 0);
    seg_set_.assign(kk, 0), seg_first_.assign(kk, 0);
    part_.assign(kk, 0), part2_.assign(kk, 0), count_.assign(kk, 0), count2_.assign(kk, 0);
    acc_.assign(kk, 0), hits_.assign(kk, 0), placed_.assign(kk, 0);
    out_.assign(active_.size(), T(0));
    compile();
  }

  int actuators() const noexcept { return static_cast<int>(active_.size()); }
  int n() const noexcept { return n_; }  ///< subapertures across (sx, sy are n x n)

  /// Row-global preprocessing in place of the taps (see the file's header). width w >= 0
  /// neighbouring chords on each side; wx and wy: n * n * 2 * (2w + 1) * n doubles each,
  /// row-major (chord c, position t along it, map m (0 sx, 1 sy), chord offset k - w, pixel
  /// u along the neighbour chord): dx(c, t) = sum wx[c][t][m][k][u] s_m(c + k - w, u) and
  /// dy(t, c) = sum wy[c][t][m][k][u] s_m(u, c + k - w), over valid in-range inputs.
  /// Coefficients on invalid or out-of-range inputs and outputs are never read: the
  /// others are packed (row_packed_size()) and set by set_row_operators_packed(). Not real
  /// time (allocates); throws std::invalid_argument on a negative or too large width or a
  /// non-finite coefficient that would be read, leaving the preprocessing unchanged.
  void set_row_operators(int width, const double* wx, const double* wy) {
    check_width(width);
    const std::size_t band = static_cast<std::size_t>(2) * (2 * width + 1) * n_;
    std::vector<double> packed[2];
    for (int axis = 0; axis < 2; ++axis) {
      const double* w = axis == 0 ? wx : wy;
      for (int c = 0; c < n_; ++c) {
        const auto in_pos = chord_inputs(width, axis, c, true);
        for (int t : chord_outputs(axis, c))
          for (int p : in_pos) {
            const double v = w[(static_cast<std::size_t>(c) * n_ + t) * band + p];
            if (!std::isfinite(v)) throw std::invalid_argument(axis == 0 ? "wx: has a non-finite coefficient"
                                                                         : "wy: has a non-finite coefficient");
            packed[axis].push_back(v);
          }
      }
    }
    set_row_operators_packed(width, packed[0].data(), packed[0].size(), packed[1].data(), packed[1].size());
  }

  /// Length of the packed row-global operator of `axis` (0: wx, 1: wy) at `width`: per
  /// chord c = 0 .. n-1, its valid outputs t in increasing order, each with its valid
  /// in-range inputs in (map m, chord offset k, pixel u) order (the dense layout of
  /// set_row_operators() with the coefficients that are never read left out). The layout
  /// of the calibration file's ROW_X and ROW_Y. Throws on a bad width.
  std::size_t row_packed_size(int width, int axis) const {
    check_width(width);
    std::size_t total = 0;
    for (int c = 0; c < n_; ++c) total += chord_outputs(axis, c).size() * chord_inputs(width, axis, c, false).size();
    return total;
  }

  /// The row-global operators from their packed form (row_packed_size()): px has nx, py
  /// ny doubles. Not real time (allocates); throws std::invalid_argument naming px or py
  /// on a wrong length or a non-finite coefficient, and on a bad width, leaving the
  /// preprocessing unchanged.
  void set_row_operators_packed(int width, const double* px, std::size_t nx, const double* py, std::size_t ny) {
    check_width(width);
    for (int axis = 0; axis < 2; ++axis) {
      const std::size_t want = row_packed_size(width, axis), got = axis == 0 ? nx : ny;
      if (got != want)
        throw std::invalid_argument(std::string(axis == 0 ? "px" : "py") + ": expected " + std::to_string(want) +
                                    " packed coefficients (the row-global operator of this pupil at width " +
                                    std::to_string(width) + "), got " + std::to_string(got));
      const double* v = axis == 0 ? px : py;
      for (std::size_t i = 0; i < got; ++i)
        if (!std::isfinite(v[i]))
          throw std::invalid_argument(std::string(axis == 0 ? "px" : "py") + ": coefficient " + std::to_string(i) +
                                      " is not finite");
    }
    std::vector<RowChord> chords;
    std::vector<int> outs, ins;
    std::vector<T> mats, def;
    std::size_t widest_in = 0, widest_out = 0;
    for (int axis = 0; axis < 2; ++axis) {
      const double* v = axis == 0 ? px : py;
      std::size_t at = 0;
      for (int c = 0; c < n_; ++c) {
        RowChord ch;
        ch.out0 = outs.size(), ch.in0 = ins.size(), ch.mat0 = mats.size(), ch.axis = axis;
        for (int g : chord_inputs(width, axis, c, false)) ins.push_back(g);
        for (int t : chord_outputs(axis, c)) outs.push_back(axis == 0 ? c * n_ + t : t * n_ + c);
        ch.outs = outs.size() - ch.out0, ch.ins = ins.size() - ch.in0;
        // the definition's copy, output-major as packed; the replay's, input-major (ins x
        // outs): its product runs as axpys over the outputs
        for (std::size_t r = 0; r < ch.outs * ch.ins; ++r) def.push_back(static_cast<T>(v[at + r]));
        for (std::size_t p = 0; p < ch.ins; ++p)
          for (std::size_t r = 0; r < ch.outs; ++r) mats.push_back(static_cast<T>(v[at + r * ch.ins + p]));
        at += ch.outs * ch.ins;
        widest_in = std::max(widest_in, ch.ins), widest_out = std::max(widest_out, ch.outs);
        chords.push_back(ch);
      }
    }
    row_chords_ = std::move(chords), row_outs_ = std::move(outs), row_ins_ = std::move(ins);
    row_mats_ = std::move(mats), row_def_ = std::move(def);
    row_in_buf_.assign(widest_in, T(0)), row_out_buf_.assign(widest_out, T(0));
    row_width_ = width;
    set_pool(pool_);  // the shares' chord buffers at the new widths
  }

  /// -1 while the taps preprocess, else the row-global operators' width w.
  int row_width() const noexcept { return row_width_; }
  /// multiply-adds of one row-global preprocessing (0 with taps).
  std::size_t row_operator_size() const noexcept { return row_mats_.size(); }

  /// Splits reconstruct() over a pool (null: one thread, the default): the
  /// preprocessing by rows (or the row-global chords), every CuReD pass of every domain
  /// (they depend only on the preprocessed differences), leaving the domains' merges,
  /// which chain from domain to domain, on the calling thread. Each share has its own
  /// scratch, made here (not real time: allocates); the split is fixed by the pool's
  /// shares, and every value is made by the same operations as on one thread, so the
  /// commands are the same bits with any pool or none (tests/cpp). The pool must outlive
  /// this object's reconstruct() calls.
  void set_pool(const Pool* pool) {
    const int shares = pool ? pool->shares() : 1;
    const std::size_t kk = static_cast<std::size_t>(k_) * k_;
    share_val_.assign(static_cast<std::size_t>(shares), std::vector<double>(kk, 0.0));
    share_off_.assign(static_cast<std::size_t>(shares), std::vector<double>(kk, 0.0));
    share_in_.assign(static_cast<std::size_t>(shares), std::vector<T>(row_in_buf_.size(), T(0)));
    share_out_.assign(static_cast<std::size_t>(shares), std::vector<T>(row_out_buf_.size(), T(0)));
    share_bad_.assign(static_cast<std::size_t>(shares) * kFlagStride, Bits(0));
    pool_ = pool;
  }
  const Pool* pool() const noexcept { return pool_; }

  /// commands (actuators()) from slope maps sx, sy (n*n, row-major, reference
  /// subtracted): the recorded schedule replayed (see the file's header).
  PCuReDStatus reconstruct(const T* sx, const T* sy, T* commands) noexcept {
    if (row_width_ >= 0) {
      for (std::size_t i = 0; i < valid_.size(); ++i)
        if (valid_[i] && !(std::isfinite(sx[i]) && std::isfinite(sy[i]))) return PCuReDStatus::NonFiniteSlopes;
      replay_rows(sx, sy);
    } else if (!replay_preprocess(sx, sy)) {  // checks the slopes as it copies them
      return PCuReDStatus::NonFiniteSlopes;
    }
    replay(out_.data());
    if (!all_finite(out_.data(), out_.size())) return PCuReDStatus::NonFiniteResult;
    std::copy(out_.begin(), out_.end(), commands);
    return PCuReDStatus::Ok;
  }

  /// The same commands by the readable algorithm, walking the geometry as it goes (the
  /// definition the replay is recorded from and tested against; slower).
  void reconstruct_reference(const T* sx, const T* sy, T* commands) noexcept {
    if (row_width_ >= 0)
      preprocess_rows(sx, sy);
    else
      preprocess(sx, sy);
    std::fill(acc_.begin(), acc_.end(), 0.0);
    std::fill(hits_.begin(), hits_.end(), 0);
    std::fill(placed_.begin(), placed_.end(), 0);
    const int d = static_cast<int>(cuts_.size()) - 1;
    for (int bi = 0; bi < d; ++bi)
      for (int bj = 0; bj < d; ++bj) domain(cuts_[bi], cuts_[bi + 1], cuts_[bj], cuts_[bj + 1]);
    for (std::size_t a = 0; a < active_.size(); ++a) {
      const int g = active_[a];
      commands[a] = static_cast<T>(hits_[g] ? acc_[g] / hits_[g] : 0.0);
    }
    const double mean = piston(commands);
    for (std::size_t a = 0; a < active_.size(); ++a) commands[a] = static_cast<T>(commands[a] - mean);
  }

 private:
  bool ok(int i, int j) const noexcept { return i >= 0 && j >= 0 && i < n_ && j < n_ && valid_[i * n_ + j]; }

  void preprocess(const T* sx, const T* sy) noexcept {
    const int hx = static_cast<int>(hx_.size()) / 2, hy = static_cast<int>(hy_.size()) / 2;
    for (int i = 0; i < n_; ++i)
      for (int j = 0; j < n_; ++j) {
        T vx = 0, vy = 0;
        if (ok(i, j)) {
          for (int t = -hx; t <= hx; ++t)
            if (ok(i, j + t)) vx += htx_[t + hx] * sx[i * n_ + j + t];
          for (int t = -hy; t <= hy; ++t)
            if (ok(i + t, j)) vy += hty_[t + hy] * sy[(i + t) * n_ + j];
        }
        dx_[i * n_ + j] = vx, dy_[i * n_ + j] = vy;
      }
  }

  // The row-global preprocessing, read off the packed operators output by output,
  // walking the geometry for each chord's inputs (the definition).
  void preprocess_rows(const T* sx, const T* sy) noexcept {
    const int w = row_width_;
    std::fill(dx_.begin(), dx_.end(), T(0));
    std::fill(dy_.begin(), dy_.end(), T(0));
    const T* coef = row_def_.data();
    for (int axis = 0; axis < 2; ++axis)
      for (int c = 0; c < n_; ++c)
        for (int t = 0; t < n_; ++t) {
          const int oi = axis == 0 ? c : t, oj = axis == 0 ? t : c;
          if (!ok(oi, oj)) continue;
          T v = 0;
          for (int m = 0; m < 2; ++m)
            for (int k = 0; k <= 2 * w; ++k)
              for (int u = 0; u < n_; ++u) {
                const int cc = c + k - w;
                const int i = axis == 0 ? cc : u, j = axis == 0 ? u : cc;
                if (ok(i, j)) v += *coef++ * (m ? sy : sx)[i * n_ + j];
              }
          (axis == 0 ? dx_ : dy_)[oi * n_ + oj] = v;
        }
  }

  void check_width(int width) const {
    if (width < 0 || width >= n_) throw std::invalid_argument("width: must be in [0, n - 1]");
  }

  // chord c's valid outputs (positions t along it, increasing)
  std::vector<int> chord_outputs(int axis, int c) const {
    std::vector<int> out;
    for (int t = 0; t < n_; ++t)
      if (ok(axis == 0 ? c : t, axis == 0 ? t : c)) out.push_back(t);
    return out;
  }

  // chord c's valid in-range inputs in (m, k, u) order: offsets in the dense band
  // (band_offsets) or flat indices into [sx; sy] (2 n^2)
  std::vector<int> chord_inputs(int width, int axis, int c, bool band_offsets) const {
    std::vector<int> in;
    for (int m = 0; m < 2; ++m)
      for (int k = 0; k <= 2 * width; ++k)
        for (int u = 0; u < n_; ++u) {
          const int cc = c + k - width;
          const int i = axis == 0 ? cc : u, j = axis == 0 ? u : cc;
          if (!ok(i, j)) continue;
          in.push_back(band_offsets ? (m * (2 * width + 1) + k) * n_ + u : m * n_ * n_ + i * n_ + j);
        }
    return in;
  }

  // The same from the packed chords: gather each chord's valid inputs, then axpys over
  // the chord's outputs, four inputs per sweep; each output still adds its terms one by
  // one in the reference's order (so the result is the same, bit for bit), while its
  // running sum stays in a register across the four.
  // Split over the pool: chords [c0, c1) per share, each share with its own gather and
  // output buffers (a chord's outputs are its own row of dx or column of dy), then the
  // steps by rows.
  void replay_rows(const T* sx, const T* sy) noexcept {
    const std::size_t nn = static_cast<std::size_t>(n_) * n_;
    detail::parallel_for(pool_, row_chords_.size(), 1, [&](std::size_t c0, std::size_t c1, int share) {
      T* __restrict in = share_in_[static_cast<std::size_t>(share)].data();
      T* __restrict acc = share_out_[static_cast<std::size_t>(share)].data();
      for (std::size_t cc = c0; cc < c1; ++cc) {
        const RowChord& ch = row_chords_[cc];
        const int* ins = row_ins_.data() + ch.in0;
        const std::size_t P = ch.ins, q = ch.outs;
        for (std::size_t p = 0; p < P; ++p) {
          const std::size_t g = static_cast<std::size_t>(ins[p]);
          in[p] = g < nn ? sx[g] : sy[g - nn];
        }
        for (std::size_t r = 0; r < q; ++r) acc[r] = T(0);
        const T* __restrict mat = row_mats_.data() + ch.mat0;
        std::size_t p = 0;
        for (; p + 4 <= P; p += 4) {
          const T b0 = in[p], b1 = in[p + 1], b2 = in[p + 2], b3 = in[p + 3];
          const T* __restrict m0 = mat + p * q;
          const T* __restrict m1 = m0 + q;
          const T* __restrict m2 = m1 + q;
          const T* __restrict m3 = m2 + q;
          for (std::size_t r = 0; r < q; ++r) {
            T v = acc[r];
            v += m0[r] * b0;
            v += m1[r] * b1;
            v += m2[r] * b2;
            v += m3[r] * b3;
            acc[r] = v;
          }
        }
        for (; p < P; ++p) {
          const T b = in[p];
          const T* __restrict col = mat + p * q;
          for (std::size_t r = 0; r < q; ++r) acc[r] += col[r] * b;
        }
        T* d = ch.axis == 0 ? dx_.data() : dy_.data();
        const int* outs = row_outs_.data() + ch.out0;
        for (std::size_t r = 0; r < q; ++r) d[outs[r]] = acc[r];
      }
    });
    detail::parallel_for(pool_, static_cast<std::size_t>(n_), 1, [&](std::size_t i0, std::size_t i1, int) {
      make_steps(i0 * static_cast<std::size_t>(n_), i1 * static_cast<std::size_t>(n_));
    });
  }

  // the steps' table: a = dx + dy and b = dx - dy in double (block kA, then kB), for
  // the subapertures [s0, s1)
  void make_steps(std::size_t s0, std::size_t s1) noexcept {
    const std::size_t nn = static_cast<std::size_t>(n_) * n_;
    double* __restrict st = steps_.data();
    const T* __restrict ax_all = dx_.data();
    const T* __restrict ay_all = dy_.data();
    for (std::size_t s = s0; s < s1; ++s) {
      const double x = ax_all[s], y = ay_all[s];
      st[s] = x + y, st[nn + s] = x - y;
    }
  }

  // sum of double(c[a]) over the actuators (lane_sum's order) / their number
  double piston(const T* c) const noexcept {
    const std::size_t na = active_.size();
    return detail::lane_sum(0, na, [&](std::size_t a) { return double(c[a]); }) /
           static_cast<double>(na ? na : std::size_t{1});
  }

  // The rows i of line q (dir > 0: j = i + q; dir < 0: j = q - i) inside the corner box.
  static void line_rows(int dir, int q, int r0, int r1, int c0, int c1, int& lo, int& hi) noexcept {
    lo = std::max(r0, dir > 0 ? c0 - q : q - c1);
    hi = std::min(r1, dir > 0 ? c1 - q : q - c0);
  }

  // One CuReD pass over the domain's corners (rows r0..r1, columns c0..c1). dir = +1:
  // lines of constant j - i carry a; dir = -1: lines of constant i + j carry -b (from
  // (i, j+1) to (i+1, j)). Writes values into part (count = 1 where placed), each
  // sub-lattice with zero mean.
  void pass(int dir, int r0, int r1, int c0, int c1, std::vector<double>& part, std::vector<int>& count) noexcept {
    auto sub = [&](int i, int j) { return i >= r0 && i < r1 && j >= c0 && j < c1 && ok(i, j); };
    auto a = [&](int i, int j) { return double(dx_[i * n_ + j]) + double(dy_[i * n_ + j]); };
    auto b = [&](int i, int j) { return double(dx_[i * n_ + j]) - double(dy_[i * n_ + j]); };
    const int lo = dir > 0 ? c0 - r1 : r0 + c0, hi = dir > 0 ? c1 - r0 : r1 + c1;
    int segments = 0;
    PassRec rec;
    rec.r0 = r0, rec.r1 = r1, rec.c0 = c0, rec.c1 = c1, rec.dir = dir, rec.eval0 = evals_rec_.size();
    // walk every line: segments and their cumulative values
    for (int q = lo; q <= hi; ++q) {
      int ilo, ihi;
      line_rows(dir, q, r0, r1, c0, c1, ilo, ihi);
      for (int i = ilo; i <= ihi; ++i) {
        const int j = dir > 0 ? i + q : q - i;
        const int g = i * k_ + j;
        // the step into (i, j) from the previous point on this line
        const int pi = i - 1, pj = dir > 0 ? j - 1 : j + 1;
        const bool linked = pi >= r0 && (dir > 0 ? sub(pi, pj) : sub(pi, j));
        if (linked) {
          const int pg = pi * k_ + pj;
          seg_[g] = seg_[pg];
          // dir < 0 adds -b: x + (-b) is x - b exactly, as the replay computes it
          val_[g] = val_[pg] + (dir > 0 ? a(pi, pj) : -b(pi, j));
        } else {
          seg_[g] = segments;
          val_[g] = 0;
          seg_off_[segments] = 0;
          seg_set_[segments] = 0;
          ++segments;
        }
      }
    }
    // link each point to the line two steps before (forward) or after (backward): its
    // term val[P] + off(P) + d - val[Q] goes into terms[m++]
    auto link = [&](int i, int j, bool forward, double* terms, int& m) {
      // dir > 0: Q = (i, j) and P = (i+1, j-1) with c(Q) = c(P) + b(i, j-1);
      // dir < 0: Q = (i, j) and P = (i-1, j-1) with c(Q) = c(P) + a(i-1, j-1)
      int pi, pj, step;
      double d;
      if (dir > 0) {
        if (forward) pi = i + 1, pj = j - 1; else pi = i - 1, pj = j + 1;
        const int si = forward ? i : pi, sj = forward ? j - 1 : j;  // the subaperture
        if (pi < r0 || pi > r1 || pj < c0 || pj > c1 || !sub(si, sj)) return;
        d = forward ? b(si, sj) : -b(si, sj);
        step = src(kB, si, sj);
      } else {
        if (forward) pi = i - 1, pj = j - 1; else pi = i + 1, pj = j + 1;
        const int si = forward ? pi : i, sj = forward ? pj : j;
        if (pi < r0 || pi > r1 || pj < c0 || pj > c1 || !sub(si, sj)) return;
        d = forward ? a(si, sj) : -a(si, sj);
        step = src(kA, si, sj);
      }
      const int pg = pi * k_ + pj;
      if (!seg_set_[seg_[pg]]) return;
      terms[m++] = val_[pg] + seg_off_[seg_[pg]] + d - val_[i * k_ + j];
      if (recording_) links_rec_.push_back({pg, seg_[pg], step, i * k_ + j});
    };
    for (int sweep = 0; sweep < 2; ++sweep) {
      const bool forward = sweep == 0;
      for (int qq = 0; qq <= hi - lo; ++qq) {
        const int q = forward ? lo + qq : hi - qq;
        int ilo, ihi;
        line_rows(dir, q, r0, r1, c0, c1, ilo, ihi);
        // each unplaced segment of line q: mean mismatch over its links
        for (int i = ilo; i <= ihi; ++i) {
          const int j = dir > 0 ? i + q : q - i;
          const int sgm = seg_[i * k_ + j];
          if (seg_set_[sgm] || seg_first_[sgm]) continue;
          double* terms = ref_terms_.data();
          int m = 0;
          const int first_link = static_cast<int>(links_rec_.size());
          for (int ii = i; ii <= ihi; ++ii) {  // the segment's points: a run from i on
            const int jj = dir > 0 ? ii + q : q - ii;
            if (seg_[ii * k_ + jj] != sgm) break;
            link(ii, jj, forward, terms, m);
          }
          seg_first_[sgm] = 1;  // visited in this sweep
          if (m) seg_off_[sgm] = sum(terms, m) / m, seg_set_[sgm] = 1;
          if (recording_ && m) evals_rec_.push_back({sgm, first_link, m, !forward});
        }
        // reset the visit marks of line q for the next sweep
        for (int i = ilo; i <= ihi; ++i) seg_first_[seg_[i * k_ + (dir > 0 ? i + q : q - i)]] = 0;
        // the first segment of each sub-lattice anchors it
        if (forward)
          for (int i = ilo; i <= ihi; ++i) {
            const int j = dir > 0 ? i + q : q - i;
            const int sgm = seg_[i * k_ + j];
            const int parity = ((i + j) % 2 + 2) % 2;
            if (!seg_set_[sgm] && !anchored_[parity] && has_step(dir, i, j, r0, r1, c0, c1)) {
              seg_set_[sgm] = 1, anchored_[parity] = 1;
              if (recording_) evals_rec_.push_back({sgm, 0, 0, false});  // anchored at offset 0
            }
          }
      }
    }
    anchored_[0] = anchored_[1] = 0;
    rec.eval1 = evals_rec_.size();
    // values, zero mean per sub-lattice; points of unplaced segments stay out
    int m[2] = {0, 0};
    for (int i = r0; i <= r1; ++i)
      for (int j = c0; j <= c1; ++j) {
        const int g = i * k_ + j;
        if (!seg_set_[seg_[g]] || !touched(i, j, r0, r1, c0, c1)) continue;
        const int p = (i + j) % 2;
        part[g] = val_[g] + seg_off_[seg_[g]];
        count[g] = 1;
        ref_par_[p][static_cast<std::size_t>(m[p]++)] = part[g];
        if (recording_) emit_par_[p].push_back({g, seg_[g]});
      }
    if (recording_) {  // the sub-lattices' emits one after the other, each in this order
      rec.emit0 = emits_rec_.size();
      emits_rec_.insert(emits_rec_.end(), emit_par_[0].begin(), emit_par_[0].end());
      rec.emit_mid = emits_rec_.size();
      emits_rec_.insert(emits_rec_.end(), emit_par_[1].begin(), emit_par_[1].end());
      rec.emit1 = emits_rec_.size();
      emit_par_[0].clear(), emit_par_[1].clear();
      passes_rec_.push_back(rec);
    }
    double mean[2];
    for (int p = 0; p < 2; ++p) mean[p] = m[p] ? sum(ref_par_[p].data(), m[p]) / m[p] : 0.0;
    for (int i = r0; i <= r1; ++i)
      for (int j = c0; j <= c1; ++j)
        if (count[i * k_ + j]) part[i * k_ + j] -= mean[(i + j) % 2];
  }

  // the sums of the means and mismatches: lane_sum's fixed order (independent partial
  // sums, fwfs/reduce.hpp), which the replay's sums over its records repeat
  static double sum(const double* x, int m) noexcept {
    return detail::lane_sum(0, static_cast<std::size_t>(m), [&](std::size_t k) { return x[k]; });
  }

  // is corner (i, j) a corner of a valid subaperture of the domain?
  bool touched(int i, int j, int r0, int r1, int c0, int c1) const noexcept {
    for (int di : {-1, 0})
      for (int dj : {-1, 0}) {
        const int si = i + di, sj = j + dj;
        if (si >= r0 && si < r1 && sj >= c0 && sj < c1 && ok(si, sj)) return true;
      }
    return false;
  }

  // does the line through corner (i, j) carry a difference out of it?
  bool has_step(int dir, int i, int j, int r0, int r1, int c0, int c1) const noexcept {
    const int si = i, sj = dir > 0 ? j : j - 1;
    return si >= r0 && si < r1 && sj >= c0 && sj < c1 && ok(si, sj);
  }

  void domain(int r0, int r1, int c0, int c1) noexcept {
    if (recording_) domains_rec_.push_back(DomainRec{});
    // the domain's corners: rows r0..r1, columns c0..c1 of the actuator grid
    for (int i = r0; i <= r1; ++i)
      for (int j = c0; j <= c1; ++j) {
        const int g = i * k_ + j;
        part_[g] = part2_[g] = 0, count_[g] = count2_[g] = 0;
      }
    pass(+1, r0, r1, c0, c1, part_, count_);    // down-right lines first
    pass(-1, r0, r1, c0, c1, part2_, count2_);  // down-left lines first
    // average the two, then shift each sub-lattice to match what earlier domains placed
    // on the shared actuators
    int m[2] = {0, 0};
    std::vector<Shared> shared[2];  // recording only
    std::vector<int> groups[kMergeGroups];
    for (int i = r0; i <= r1; ++i)
      for (int j = c0; j <= c1; ++j) {
        const int g = i * k_ + j;
        const int c = (count_[g] ? 1 : 0) + (count2_[g] ? 1 : 0);
        const int p = (i + j) % 2;
        if (recording_ && c) {
          groups[count_[g] && count2_[g] ? kBoth : count_[g] ? kFirst : kSecond].push_back(g);
          groups[p ? kOdd : kEven].push_back(g);
        }
        part_[g] = c ? ((count_[g] ? part_[g] : 0.0) + (count2_[g] ? part2_[g] : 0.0)) / c : 0.0;
        count_[g] = c;
        if (c && placed_[g]) {
          ref_par_[p][static_cast<std::size_t>(m[p]++)] = acc_[g] / hits_[g] - part_[g];
          if (recording_)
            shared[p].push_back({g, power_of_two(hits_[g]) ? 1 : 0, double(hits_[g]), 1.0 / hits_[g], 0});
        }
      }
    double shift[2];
    for (int p = 0; p < 2; ++p) shift[p] = m[p] ? sum(ref_par_[p].data(), m[p]) / m[p] : 0.0;
    for (int i = r0; i <= r1; ++i)
      for (int j = c0; j <= c1; ++j) {
        const int g = i * k_ + j;
        if (!count_[g]) continue;
        acc_[g] += part_[g] + shift[(i + j) % 2];
        hits_[g] += 1;
        placed_[g] = 1;
      }
    if (recording_) {
      DomainRec& dr = domains_rec_.back();
      for (int k = 0; k < kMergeGroups; ++k) {
        dr.group0[k] = merge_g_.size();
        merge_g_.insert(merge_g_.end(), groups[k].begin(), groups[k].end());
      }
      dr.group0[kMergeGroups] = merge_g_.size();
      for (int p = 0; p < 2; ++p) {
        dr.shared0[p] = shared_rec_.size();
        shared_rec_.insert(shared_rec_.end(), shared[p].begin(), shared[p].end());
        dr.shared1[p] = shared_rec_.size();
      }
    }
  }

  // ---- the recorded schedule and its replay ----
  enum StepBlock { kA = 0, kB = 1 };  // blocks of steps_: a, b (a sign comes with the op's list)
  int src(StepBlock block, int i, int j) const noexcept { return static_cast<int>(block) * n_ * n_ + i * n_ + j; }
  struct Link { int pg, spg, src, g; };  // term val[pg] + off[spg] + steps[src] (- if negative) - val[g]
  // off[seg] = lane sum of count link terms / count; count 0: off[seg] = 0 (an anchor)
  struct Eval { int seg, first, count; bool negative; };
  struct Emit { int g, seg; };  // part[g] = val[g] + off[seg], then minus its sub-lattice mean
  struct PassRec {
    // emits [emit0, emit_mid) on the even sub-lattice, [emit_mid, emit1) on the odd one
    // the walk: the domain's corner box and the lines' direction (see replay_walk)
    int r0 = 0, r1 = 0, c0 = 0, c1 = 0, dir = 1;
    std::size_t eval0 = 0, eval1 = 0, emit0 = 0, emit_mid = 0, emit1 = 0;
  };
  // a domain's merge as lists of actuators by kind: placed by both passes, by the first
  // only, by the second only; then all of them by sub-lattice (even, odd)
  enum MergeGroup { kBoth = 0, kFirst = 1, kSecond = 2, kEven = 3, kOdd = 4, kMergeGroups = 5 };
  // an actuator an earlier domain placed: mismatch term acc[g] / hits - part[g]
  // (pow2: hits a power of two, the division is the product with inv_hits)
  // (slot: g's place in avg_, set after recording)
  struct Shared { int g, pow2; double hits, inv_hits; std::size_t slot = 0; };
  struct DomainRec { std::size_t group0[kMergeGroups + 1] = {}, shared0[2] = {}, shared1[2] = {}; };

  /// Runs the reference once on zero slopes, recording the schedule.
  void compile() {
    const std::size_t nn = static_cast<std::size_t>(n_) * n_;
    std::vector<T> zeros(nn, T(0));
    std::vector<T> out(active_.size());
    recording_ = true;
    reconstruct_reference(zeros.data(), zeros.data(), out.data());
    recording_ = false;
    // commands = acc / hits: a product with the exact reciprocal where hits is a power of
    // two (1, 2 or 4 with domains: every actuator), 0 x acc = 0 where hits = 0 (acc
    // stays 0 there), divisions for the rest
    final_inv_.assign(active_.size(), 0.0);
    final_div_.clear();
    for (std::size_t a = 0; a < active_.size(); ++a) {
      const int h = hits_[active_[a]];
      if (power_of_two(h))
        final_inv_[a] = 1.0 / h;
      else if (h)
        final_div_.push_back({static_cast<int>(a), double(h)});
    }
    steps_.assign(2 * nn, 0.0);
    pass_out_.assign(emits_rec_.size(), 0.0);
    // the merges' tables: for each actuator of a domain's groups kBoth, kFirst, kSecond
    // (merge_g_ entries k), where its first and second pass put its value in pass_out_;
    // for each entry of the groups kEven, kOdd and each shared actuator, its slot k
    const std::size_t kk = static_cast<std::size_t>(k_) * k_;
    merge_pv1_.assign(merge_g_.size(), 0), merge_pv2_.assign(merge_g_.size(), 0);
    merge_slot_.assign(merge_g_.size(), 0);
    avg_.assign(merge_g_.size(), 0.0);
    std::vector<int> at1(kk, -1), at2(kk, -1), at_slot(kk, -1);
    for (std::size_t d = 0; d < domains_rec_.size(); ++d) {
      const PassRec& p1 = passes_rec_[2 * d];
      const PassRec& p2 = passes_rec_[2 * d + 1];
      for (std::size_t k = p1.emit0; k < p1.emit1; ++k) at1[static_cast<std::size_t>(emits_rec_[k].g)] = static_cast<int>(k);
      for (std::size_t k = p2.emit0; k < p2.emit1; ++k) at2[static_cast<std::size_t>(emits_rec_[k].g)] = static_cast<int>(k);
      DomainRec& dr = domains_rec_[d];
      for (std::size_t k = dr.group0[kBoth]; k < dr.group0[kEven]; ++k) {
        const auto g = static_cast<std::size_t>(merge_g_[k]);
        merge_pv1_[k] = std::max(at1[g], 0), merge_pv2_[k] = std::max(at2[g], 0);
        at_slot[g] = static_cast<int>(k);
      }
      for (std::size_t k = dr.group0[kEven]; k < dr.group0[kMergeGroups]; ++k)
        merge_slot_[k] = at_slot[static_cast<std::size_t>(merge_g_[k])];
      for (int q = 0; q < 2; ++q)
        for (std::size_t k = dr.shared0[q]; k < dr.shared1[q]; ++k)
          shared_rec_[k].slot = static_cast<std::size_t>(at_slot[static_cast<std::size_t>(shared_rec_[k].g)]);
      for (std::size_t k = p1.emit0; k < p1.emit1; ++k) at1[static_cast<std::size_t>(emits_rec_[k].g)] = -1;
      for (std::size_t k = p2.emit0; k < p2.emit1; ++k) at2[static_cast<std::size_t>(emits_rec_[k].g)] = -1;
    }
    valid_bits64_.resize(nn);
    for (std::size_t s = 0; s < nn; ++s) valid_bits64_[s] = valid_[s] ? ~std::uint64_t(0) : 0;
    const int hx = static_cast<int>(hx_.size()) / 2, hy = static_cast<int>(hy_.size()) / 2;
    valid_bits_.resize(nn);
    for (std::size_t s = 0; s < nn; ++s) valid_bits_[s] = valid_[s] ? ~Bits(0) : Bits(0);
    rows_pad_.assign(static_cast<std::size_t>(n_) * (n_ + 2 * hx), T(0));
    cols_pad_.assign(static_cast<std::size_t>(n_ + 2 * hy) * n_, T(0));
    set_pool(pool_);
  }

  /// preprocess() as contiguous passes: the slopes of valid subapertures copied into
  /// zero-padded maps (so that every tap can be applied, invalid ones adding +-0, which
  /// leaves a sum as it was), then each tap added over a whole row, in the reference's
  /// tap order, in T. The values at invalid subapertures (0 in the reference) are left
  /// as computed: the schedule never reads them (steps and links only cross valid
  /// subapertures). The copy also checks the slopes: false if one on a valid
  /// subaperture is not finite. The copy is bitwise (the slope's bits AND the valid
  /// subaperture's all-ones mask, so that NaN off the pupil is never read as a value)
  /// and the check is on the exponent's bits (all ones: inf or NaN), integer operations
  /// that vectorise where a branch per pixel would not.
  bool replay_preprocess(const T* sx, const T* sy) noexcept {
    const int n = n_, hx = static_cast<int>(hx_.size()) / 2, hy = static_cast<int>(hy_.size()) / 2;
    const int wx = n + 2 * hx;
    const Bits* __restrict mask = valid_bits_.data();
    T* __restrict rp = rows_pad_.data();
    T* __restrict cp = cols_pad_.data();
    constexpr Bits kExponent = sizeof(T) == 4 ? Bits(0x7f800000u) : Bits(0x7ff0000000000000ull);
    const T* hxs = htx_.data();
    const T* hys = hty_.data();
    const int lx = 2 * hx + 1, ly = 2 * hy + 1;
    Bits* flags = share_bad_.data();
    // rows [i0, i1): the slopes copied (and checked), then the x-taps of the row, which
    // read that row of the padded sx map only
    detail::parallel_for(pool_, static_cast<std::size_t>(n), 1, [&](std::size_t i0, std::size_t i1, int share) {
      Bits bad = 0;
      for (std::size_t i = i0; i < i1; ++i) {
        const std::size_t s0 = i * static_cast<std::size_t>(n);
        T* __restrict rr = rp + i * static_cast<std::size_t>(wx) + hx;
        T* __restrict cr = cp + (i + static_cast<std::size_t>(hy)) * n;
        for (int j = 0; j < n; ++j) {
          Bits x, y;
          std::memcpy(&x, sx + s0 + j, sizeof(T));
          std::memcpy(&y, sy + s0 + j, sizeof(T));
          x &= mask[s0 + j], y &= mask[s0 + j];
          bad |= Bits((x & kExponent) == kExponent) | Bits((y & kExponent) == kExponent);
          std::memcpy(rr + j, &x, sizeof(T));
          std::memcpy(cr + j, &y, sizeof(T));
        }
        // the taps added over a whole row (contiguous lanes), three per sweep, each output
        // still summing its terms one by one in tap order from 0 as the reference does
        const T* __restrict r = rp + i * static_cast<std::size_t>(wx);
        T* __restrict ax = dx_.data() + s0;
        for (int j = 0; j < n; ++j) ax[j] = T(0);
        int t = 0;
        for (; t + 3 <= lx; t += 3) {
          const T h0 = hxs[t], h1 = hxs[t + 1], h2 = hxs[t + 2];
          const T* __restrict rt = r + t;
          for (int j = 0; j < n; ++j) ax[j] = ((ax[j] + h0 * rt[j]) + h1 * rt[j + 1]) + h2 * rt[j + 2];
        }
        for (; t < lx; ++t) {
          const T h = hxs[t];
          for (int j = 0; j < n; ++j) ax[j] += h * r[j + t];
        }
      }
      flags[static_cast<std::size_t>(share) * kFlagStride] = bad;
    });
    Bits bad = 0;
    for (int sh = 0, shares = pool_ ? pool_->shares() : 1; sh < shares; ++sh) {
      bad |= flags[static_cast<std::size_t>(sh) * kFlagStride];
      flags[static_cast<std::size_t>(sh) * kFlagStride] = 0;  // a share with no rows leaves its flag alone
    }
    if (bad) return false;
    // rows [i0, i1): the y-taps (rows i .. i + 2 hy of the padded sy map) and the steps
    detail::parallel_for(pool_, static_cast<std::size_t>(n), 1, [&](std::size_t i0, std::size_t i1, int) {
      for (std::size_t i = i0; i < i1; ++i) {
        const T* __restrict c = cp + i * static_cast<std::size_t>(n);
        T* __restrict ay = dy_.data() + i * static_cast<std::size_t>(n);
        for (int j = 0; j < n; ++j) ay[j] = T(0);
        int t = 0;
        for (; t + 3 <= ly; t += 3) {
          const T h0 = hys[t], h1 = hys[t + 1], h2 = hys[t + 2];
          const T* __restrict c0 = c + static_cast<std::size_t>(t) * n;
          const T* __restrict c1 = c0 + n;
          const T* __restrict c2 = c1 + n;
          for (int j = 0; j < n; ++j) ay[j] = ((ay[j] + h0 * c0[j]) + h1 * c1[j]) + h2 * c2[j];
        }
        for (; t < ly; ++t) {
          const T h = hys[t];
          const T* __restrict ct = c + static_cast<std::size_t>(t) * n;
          for (int j = 0; j < n; ++j) ay[j] += h * ct[j];
        }
        make_steps(i * static_cast<std::size_t>(n), (i + 1) * static_cast<std::size_t>(n));  // the row, still in L1
      }
    });
    return true;
  }

  /// The pass's walk, row by row over the domain's corner box. A line's walk is a running
  /// sum along it, but every step reads the point one row up, so the steps into one row
  /// are independent: each row is one vectorised sweep over contiguous lanes. The
  /// reference's rule, corner by corner: dir > 0, (i, j) is linked to (i-1, j-1) when
  /// subaperture (i-1, j-1) is valid and in the domain (i > r0, j > c0), val = val(i-1,
  /// j-1) + a(i-1, j-1); dir < 0, linked to (i-1, j+1) through subaperture (i-1, j) (i >
  /// r0, j < c1), val = val(i-1, j+1) - b(i-1, j) (the reference adds -b: the same
  /// value); an unlinked corner starts a segment at +0. The same operation on the same
  /// operands as the reference, so the same value: the mask is applied to the bits.
  void replay_walk(const PassRec& p, double* val) noexcept {
    const std::size_t nn = static_cast<std::size_t>(n_) * n_;
    const std::uint64_t* mask = valid_bits64_.data();
    for (int j = p.c0; j <= p.c1; ++j) val[static_cast<std::size_t>(p.r0) * k_ + j] = 0.0;
    for (int i = p.r0 + 1; i <= p.r1; ++i) {
      double* __restrict cur = val + static_cast<std::size_t>(i) * k_;
      const double* __restrict prev = val + static_cast<std::size_t>(i - 1) * k_;
      const std::size_t s = static_cast<std::size_t>(i - 1) * n_;  // subaperture row i - 1
      const std::uint64_t* __restrict m = mask + s;
      if (p.dir > 0) {
        const double* __restrict a = steps_.data() + s;  // block kA
        cur[p.c0] = 0.0;
        for (int j = p.c0 + 1; j <= p.c1; ++j) {
          const double v = prev[j - 1] + a[j - 1];
          std::uint64_t bits;
          std::memcpy(&bits, &v, sizeof v);
          bits &= m[j - 1];
          std::memcpy(cur + j, &bits, sizeof v);
        }
      } else {
        const double* __restrict b = steps_.data() + nn + s;  // block kB
        for (int j = p.c0; j < p.c1; ++j) {
          const double v = prev[j + 1] - b[j];
          std::uint64_t bits;
          std::memcpy(&bits, &v, sizeof v);
          bits &= m[j];
          std::memcpy(cur + j, &bits, sizeof v);
        }
        cur[p.c1] = 0.0;
      }
    }
  }

  // one pass on a share's scratch (val, off: k_ * k_ doubles each): its emitted values,
  // each minus its sub-lattice's mean, into out[k - emit0] for the pass's emits k
  void replay_pass(const PassRec& p, double* __restrict val, double* __restrict off,
                   double* __restrict out) noexcept {
    const double* __restrict st = steps_.data();
    replay_walk(p, val);
    const Link* links = links_rec_.data();
    for (std::size_t k = p.eval0; k < p.eval1; ++k) {
      const Eval& e = evals_rec_[k];
      if (!e.count) {
        off[e.seg] = 0.0;
        continue;
      }
      const std::size_t l0 = static_cast<std::size_t>(e.first), l1 = l0 + static_cast<std::size_t>(e.count);
      const double s = e.negative ? detail::lane_sum(l0, l1, [&](std::size_t l) {
        const Link& x = links[l];
        return val[x.pg] + off[x.spg] - st[x.src] - val[x.g];
      }) : detail::lane_sum(l0, l1, [&](std::size_t l) {
        const Link& x = links[l];
        return val[x.pg] + off[x.spg] + st[x.src] - val[x.g];
      });
      off[e.seg] = s / e.count;
    }
    // part = (val + off) - the sub-lattice's mean of (val + off): the values gathered
    // into the contiguous output, summed there, then reduced by the mean in place
    const Emit* emits = emits_rec_.data();
    double* __restrict v = out;  // v[k - emit0], k in [emit0, emit1)
    const std::size_t e0 = p.emit0, mid = p.emit_mid - e0, e1 = p.emit1 - e0;
    for (std::size_t k = 0; k < e1; ++k) v[k] = val[emits[e0 + k].g] + off[emits[e0 + k].seg];
    auto mean = [&](std::size_t k0, std::size_t k1) {
      return k1 > k0 ? detail::lane_sum(k0, k1, [&](std::size_t k) { return v[k]; }) / static_cast<int>(k1 - k0)
                     : 0.0;
    };
    const double m0 = mean(0, mid), m1 = mean(mid, e1);
    for (std::size_t k = 0; k < mid; ++k) v[k] -= m0;
    for (std::size_t k = mid; k < e1; ++k) v[k] -= m1;
  }

  // domain d's two passes' values combined where the reference's merge averages them,
  // into avg_ in merge_g_'s order (its groups kBoth, kFirst, kSecond): the reference's
  // (part1 or 0) + (part2 or 0) over c = 1 or 2 passes (the reciprocal of c is exact,
  // so the product equals the quotient), on the same operands
  void combine(std::size_t d) noexcept {
    const double* __restrict pv = pass_out_.data();
    double* __restrict avg = avg_.data();
    const int* __restrict i1 = merge_pv1_.data();
    const int* __restrict i2 = merge_pv2_.data();
    const std::size_t* gr = domains_rec_[d].group0;
    for (std::size_t k = gr[kBoth]; k < gr[kBoth + 1]; ++k) avg[k] = (pv[i1[k]] + pv[i2[k]]) * 0.5;
    for (std::size_t k = gr[kFirst]; k < gr[kFirst + 1]; ++k) avg[k] = (pv[i1[k]] + 0.0) * 1.0;
    for (std::size_t k = gr[kSecond]; k < gr[kSecond + 1]; ++k) avg[k] = (0.0 + pv[i2[k]]) * 1.0;
  }

  void replay(T* commands) noexcept {
    // every pass of every domain (they read only the steps) and each domain's average of
    // its two passes, split over the pool: by domains when there are at least as many
    // as shares, else by passes (the averages then on this thread)
    double* pv = pass_out_.data();
    const std::size_t domains = domains_rec_.size();
    const int shares = pool_ ? pool_->shares() : 1;
    auto run = [&](std::size_t k, int share) {
      double* val = share_val_[static_cast<std::size_t>(share)].data();
      double* off = share_off_[static_cast<std::size_t>(share)].data();
      replay_pass(passes_rec_[k], val, off, pv + passes_rec_[k].emit0);
    };
    if (domains >= static_cast<std::size_t>(shares)) {
      detail::parallel_for(pool_, domains, 1, [&](std::size_t d0, std::size_t d1, int share) {
        for (std::size_t d = d0; d < d1; ++d) run(2 * d, share), run(2 * d + 1, share), combine(d);
      });
    } else {
      detail::parallel_for(pool_, passes_rec_.size(), 1, [&](std::size_t k0, std::size_t k1, int share) {
        for (std::size_t k = k0; k < k1; ++k) run(k, share);
      });
      for (std::size_t d = 0; d < domains; ++d) combine(d);
    }
    // the merges, domain after domain: each sub-lattice shifted to match what the
    // earlier domains placed on the shared actuators, then accumulated
    std::fill(acc_.begin(), acc_.end(), 0.0);
    double* __restrict acc = acc_.data();
    const double* __restrict avg = avg_.data();
    const int* mg = merge_g_.data();
    const int* slot = merge_slot_.data();
    const Shared* shared = shared_rec_.data();
    for (std::size_t d = 0; d < domains; ++d) {
      const DomainRec& dr = domains_rec_[d];
      const std::size_t* gr = dr.group0;
      double shift[2];
      for (int q = 0; q < 2; ++q) {
        const std::size_t k0 = dr.shared0[q], k1 = dr.shared1[q];
        // a division by a power of two is the product with its exact reciprocal
        shift[q] = k1 > k0 ? detail::lane_sum(k0, k1, [&](std::size_t k) {
          const Shared& x = shared[k];
          return (x.pow2 ? acc[x.g] * x.inv_hits : acc[x.g] / x.hits) - avg[x.slot];
        }) / static_cast<int>(k1 - k0) : 0.0;
      }
      for (int q = 0; q < 2; ++q)
        for (std::size_t k = gr[kEven + q]; k < gr[kEven + q + 1]; ++k) acc[mg[k]] += avg[slot[k]] + shift[q];
    }
    const int* active = active_.data();
    const double* inv = final_inv_.data();
    for (std::size_t a = 0; a < active_.size(); ++a) commands[a] = static_cast<T>(acc[active[a]] * inv[a]);
    for (const Division& x : final_div_) commands[x.a] = static_cast<T>(acc[active[x.a]] / x.hits);
    const double mean = piston(commands);
    for (std::size_t a = 0; a < active_.size(); ++a) commands[a] = static_cast<T>(commands[a] - mean);
  }

  // no inf or NaN in x[0, m) (the exponent's bits: integer operations that vectorise)
  static bool all_finite(const T* x, std::size_t m) noexcept {
    constexpr Bits kExponent = sizeof(T) == 4 ? Bits(0x7f800000u) : Bits(0x7ff0000000000000ull);
    Bits bad = 0;
    for (std::size_t i = 0; i < m; ++i) {
      Bits b;
      std::memcpy(&b, x + i, sizeof(T));
      bad |= Bits((b & kExponent) == kExponent);
    }
    return !bad;
  }

  static bool power_of_two(int h) noexcept { return h > 0 && (h & (h - 1)) == 0; }

  bool recording_ = false;
  struct Division { int a; double hits; };
  std::vector<double> final_inv_;
  std::vector<Division> final_div_;
  std::vector<Link> links_rec_;
  std::vector<Eval> evals_rec_;
  std::vector<Emit> emits_rec_;
  std::vector<PassRec> passes_rec_;
  std::vector<int> merge_g_;  // the domains' merge groups (DomainRec::group0)
  std::vector<int> merge_pv1_, merge_pv2_, merge_slot_;  // the merges' tables (compile())
  std::vector<double> avg_;  // the domains' averaged pass values, in merge_g_'s order
  std::vector<Shared> shared_rec_;
  std::vector<DomainRec> domains_rec_;
  std::vector<Emit> emit_par_[2];  // one pass's emits per sub-lattice, while recording
  std::vector<double> steps_, pass_out_;  // pass_out_: every pass's emitted values, in emit order
  // the split: the pool (null: one thread) and each share's scratch (set_pool())
  const Pool* pool_ = nullptr;
  static constexpr std::size_t kFlagStride = 64;  // share flags a cache line (or more) apart
  std::vector<std::vector<double>> share_val_, share_off_;
  std::vector<std::vector<T>> share_in_, share_out_;
  std::vector<T> rows_pad_, cols_pad_;  // the replay's zero-padded slope maps
  using Bits = std::conditional_t<sizeof(T) == 4, std::uint32_t, std::uint64_t>;
  static_assert(sizeof(Bits) == sizeof(T), "PCuReD: T must be float or double");
  std::vector<Bits> valid_bits_;  // all ones on valid subapertures, else 0
  std::vector<Bits> share_bad_;   // the preprocessing's per-share "a slope is not finite" flags
  std::vector<std::uint64_t> valid_bits64_;  // the same for the walk's doubles

  int n_, k_;
  std::vector<int> valid_, active_;
  std::vector<T> out_;  // the replay's commands, copied out when finite
  std::vector<double> hx_, hy_;
  std::vector<T> htx_, hty_;  // the taps in T, the preprocessing's precision
  std::vector<int> cuts_;
  std::vector<T> dx_, dy_;  // the preprocessing's differences, in T
  std::vector<double> part_, part2_, acc_, val_, seg_off_;
  std::vector<double> ref_terms_, ref_par_[2];  // the reference's terms of its sums
  std::vector<int> count_, count2_, hits_, placed_, seg_, seg_set_, seg_first_;
  int anchored_[2] = {0, 0};
  // row-global preprocessing (set_row_operators); row_width_ < 0: the taps
  struct RowChord { std::size_t out0, in0, mat0, outs, ins; int axis; };
  int row_width_ = -1;
  std::vector<RowChord> row_chords_;
  std::vector<int> row_outs_, row_ins_;
  std::vector<T> row_mats_, row_def_, row_in_buf_, row_out_buf_;  // in T: half the memory traffic in float
};

/// Former name, kept for source compatibility.
template <class T>
using Pcured [[deprecated("renamed fwfs::PCuReD")]] = PCuReD<T>;

}  // namespace fwfs
