// fwfs/supernodal.hpp -- the real-time solve of a sparse SPD system factorised once,
// A = L D L^T, with L stored in supernodes (dense column blocks) and an ordering from a
// geometric nested dissection of the unknowns' grid.
//
// Why (measured at the ELT case, 4453 actuators, docs/spec.md section 5.5): the commands
// fit's solve through Eigen's compressed-column walk (SimplicialLDLT, AMD) took ~500 us,
// ~1 ns per entry of L in each triangular solve: an index load, a gathered and a
// scattered value per multiply-add. A supernode -- consecutive columns j .. j+w-1 stored
// as one dense block over the union of their row patterns (a relaxed amalgamation: a few
// stored zeros buy wide blocks) -- is solved by streaming the block contiguously (axpys
// four columns at a time forward, dot products four columns at a time back, in fixed
// SIMD lanes) and touches its index list once per block instead of once per entry.
//
// The ordering. nested_dissection() orders unknowns sitting on a square grid (integer
// coordinates, couplings reaching at most `reach` grid steps along each axis): the box is
// cut across its longer side by a separator `reach` lines wide, the two halves are
// ordered first (recursively), the separator last. The factor's fill then stays in the
// separators' dense blocks, and the two halves of the top cut are independent subtrees
// of the elimination: their columns update only their own rows and the top separator's.
// The solve uses that for two threads: forward, the halves run in parallel, the second
// half's updates of the separator going into a buffer added afterwards (so the same
// additions happen in the same order with 1 or 2 threads: the same bits); then the
// separator; backward, the separator first, then the halves in parallel.
//
// Precision: S (float or double) is the storage and the arithmetic of the solve; the
// factorisation itself is done in double (Eigen) and rounded once to S.
#pragma once

#include <Eigen/Core>
#include <Eigen/Sparse>
#include <Eigen/SparseCholesky>

#include <algorithm>
#include <iterator>
#include <cstddef>
#include <stdexcept>
#include <string>
#include <vector>

#include "pool.hpp"

namespace fwfs {

/// A nested-dissection ordering of unknowns on a grid (see the file's note).
struct GridOrdering {
  std::vector<int> order;  ///< order[p] = the unknown eliminated p-th
  int first_end = 0;       ///< positions [0, first_end): the top cut's first half
  int second_end = 0;      ///< [first_end, second_end): its second half; [second_end, n): the top separator
};

namespace detail {
/// nested_dissection's leaves: boxes of at most this many unknowns are not cut further
constexpr std::size_t kLeaf = 16;

inline void dissect(std::vector<int>& ids, const std::vector<int>& ys, const std::vector<int>& xs, int reach,
                    std::vector<int>& out, int depth, GridOrdering* top) {
  if (ids.empty()) return;
  int y0 = ys[static_cast<std::size_t>(ids[0])], y1 = y0, x0 = xs[static_cast<std::size_t>(ids[0])], x1 = x0;
  for (int i : ids) {
    const auto k = static_cast<std::size_t>(i);
    y0 = std::min(y0, ys[k]), y1 = std::max(y1, ys[k]), x0 = std::min(x0, xs[k]), x1 = std::max(x1, xs[k]);
  }
  const bool across_x = (x1 - x0) >= (y1 - y0);
  const int lo = across_x ? x0 : y0, hi = across_x ? x1 : y1;
  // a leaf: too narrow to cut into two non-empty halves, or small enough to be one block
  if (hi - lo + 1 <= 2 * reach + 1 || ids.size() <= kLeaf) {
    std::sort(ids.begin(), ids.end(), [&](int a, int b) {
      const auto ka = static_cast<std::size_t>(a), kb = static_cast<std::size_t>(b);
      return across_x ? (xs[ka] != xs[kb] ? xs[ka] < xs[kb] : ys[ka] < ys[kb])
                      : (ys[ka] != ys[kb] ? ys[ka] < ys[kb] : xs[ka] < xs[kb]);
    });
    out.insert(out.end(), ids.begin(), ids.end());
    if (top && depth == 0) top->first_end = top->second_end = static_cast<int>(out.size());
    return;
  }
  const int cut = lo + (hi - lo + 1 - reach) / 2;  // separator lines [cut, cut + reach)
  std::vector<int> a, b, s;
  for (int i : ids) {
    const int c = across_x ? xs[static_cast<std::size_t>(i)] : ys[static_cast<std::size_t>(i)];
    (c < cut ? a : c >= cut + reach ? b : s).push_back(i);
  }
  ids.clear();
  ids.shrink_to_fit();
  dissect(a, ys, xs, reach, out, depth + 1, nullptr);
  if (top && depth == 0) top->first_end = static_cast<int>(out.size());
  dissect(b, ys, xs, reach, out, depth + 1, nullptr);
  if (top && depth == 0) top->second_end = static_cast<int>(out.size());
  std::sort(s.begin(), s.end(), [&](int p, int q) {
    const auto kp = static_cast<std::size_t>(p), kq = static_cast<std::size_t>(q);
    return across_x ? (ys[kp] != ys[kq] ? ys[kp] < ys[kq] : xs[kp] < xs[kq])
                    : (xs[kp] != xs[kq] ? xs[kp] < xs[kq] : ys[kp] < ys[kq]);
  });
  out.insert(out.end(), s.begin(), s.end());
}
}  // namespace detail

/// Orders unknowns k at grid points (ys[k], xs[k]) whose couplings reach at most `reach`
/// (>= 1) steps along each axis.
inline GridOrdering nested_dissection(const std::vector<int>& ys, const std::vector<int>& xs, int reach) {
  if (ys.size() != xs.size()) throw std::invalid_argument("nested_dissection: ys and xs differ in length");
  if (reach < 1) throw std::invalid_argument("nested_dissection: reach must be >= 1");
  GridOrdering g;
  std::vector<int> ids(ys.size());
  for (std::size_t k = 0; k < ids.size(); ++k) ids[k] = static_cast<int>(k);
  g.order.reserve(ids.size());
  detail::dissect(ids, ys, xs, reach, g.order, 0, &g);
  return g;
}

template <class S>
class SupernodalLdlt {
 public:
  SupernodalLdlt() = default;

  /// Factorises the SPD matrix A (n x n, already in elimination order). [0, first_end)
  /// and [first_end, second_end) must be independent blocks (no entry of A couples them)
  /// followed by the rest: the split of solve() over two threads (first_end = second_end
  /// = n: no split). `who` names the system in the error thrown when A is not SPD or the
  /// blocks are coupled.
  void compute(const Eigen::SparseMatrix<double>& A, int first_end, int second_end, const std::string& who) {
    const int n = static_cast<int>(A.rows());
    if (A.cols() != n || first_end < 0 || first_end > second_end || second_end > n)
      throw std::invalid_argument(who + ": expected a square matrix and 0 <= first_end <= second_end <= n");
    Eigen::SimplicialLDLT<Eigen::SparseMatrix<double>, Eigen::Lower, Eigen::NaturalOrdering<int>> f(A);
    if (f.info() != Eigen::Success) throw std::runtime_error(who + ": the matrix could not be factorised");
    const Eigen::VectorXd d = f.vectorD();
    for (int i = 0; i < n; ++i)
      if (!(d[i] > 0)) throw std::runtime_error(who + ": the matrix is not positive definite");
    const auto& L = f.matrixL().nestedExpression();  // unit lower, compressed columns
    // the strictly lower pattern and values of each column
    std::vector<std::vector<int>> rows(static_cast<std::size_t>(n));
    std::vector<std::vector<double>> vals(static_cast<std::size_t>(n));
    for (int j = 0; j < n; ++j)
      for (Eigen::SparseMatrix<double>::InnerIterator it(L, j); it; ++it)
        if (it.row() > j) {
          rows[static_cast<std::size_t>(j)].push_back(static_cast<int>(it.row()));
          vals[static_cast<std::size_t>(j)].push_back(it.value());
        }
    for (auto& r : rows)
      if (!std::is_sorted(r.begin(), r.end())) throw std::runtime_error(who + ": unsorted factor");
    // the blocks' independence: a column of the first block has no row in the second
    for (int j = 0; j < first_end; ++j)
      for (int r : rows[static_cast<std::size_t>(j)])
        if (r >= first_end && r < second_end) throw std::invalid_argument(who + ": the two blocks are coupled");
    // supernodes: runs of consecutive columns stored as one dense block over the union
    // of their row patterns (the entries outside a column's own pattern are zeros),
    // grown while the block holds at most kRelax times the factor's own entries of its
    // columns (a relaxed amalgamation: a few stored zeros buy wide blocks, whose solves
    // stream instead of gathering); never across the block boundaries
    nodes_.clear();
    std::vector<std::vector<int>> below_of;  // per node: its rows below the block
    for (int j = 0; j < n;) {
      std::vector<int> u = rows[static_cast<std::size_t>(j)];
      std::size_t own = u.size();
      int w = 1;
      while (j + w < n && j + w != first_end && j + w != second_end) {
        const int q = j + w;
        const auto& pq = rows[static_cast<std::size_t>(q)];
        std::vector<int> merged;
        merged.reserve(u.size() + pq.size());
        std::set_union(u.begin(), u.end(), pq.begin(), pq.end(), std::back_inserter(merged));
        merged.erase(std::remove(merged.begin(), merged.end(), q), merged.end());
        const std::size_t w1 = static_cast<std::size_t>(w) + 1;
        const std::size_t stored = w1 * (w1 - 1) / 2 + merged.size() * w1;
        if (static_cast<double>(stored) > kRelax * static_cast<double>(own + pq.size()) + kSlack) break;
        u.swap(merged);
        own += pq.size();
        ++w;
      }
      u.erase(std::remove_if(u.begin(), u.end(), [&](int r) { return r < j + w; }), u.end());
      nodes_.push_back({j, w, static_cast<int>(u.size()), 0, 0, 0});
      below_of.push_back(std::move(u));
      j += w;
    }
    // dense storage: per node the w x w unit lower triangle's strict part (column-major
    // w x w), then the m x w block below it (column-major), m its rows below
    std::size_t nv = 0, nr = 0, tmax = 1;
    for (auto& s : nodes_) {
      s.values = nv, s.rows = nr;
      nv += static_cast<std::size_t>(s.width) * s.width + static_cast<std::size_t>(s.m) * s.width;
      nr += static_cast<std::size_t>(s.m);
      tmax = std::max(tmax, static_cast<std::size_t>(s.m));
    }
    values_.assign(nv, S(0));
    rows_.assign(nr, 0);
    for (std::size_t q = 0; q < nodes_.size(); ++q) {
      const Node& s = nodes_[q];
      const auto& below = below_of[q];
      std::copy(below.begin(), below.end(), rows_.begin() + static_cast<std::ptrdiff_t>(s.rows));
      for (int c = 0; c < s.width; ++c) {
        const auto& r = rows[static_cast<std::size_t>(s.first + c)];
        const auto& v = vals[static_cast<std::size_t>(s.first + c)];
        S* tri = values_.data() + s.values + static_cast<std::size_t>(c) * s.width;
        S* blk = values_.data() + s.values + static_cast<std::size_t>(s.width) * s.width + static_cast<std::size_t>(c) * s.m;
        auto at = below.begin();
        for (std::size_t k = 0; k < r.size(); ++k) {
          const int row = r[k];
          if (row < s.first + s.width) {
            tri[row - s.first] = static_cast<S>(v[k]);
          } else {
            at = std::lower_bound(at, below.end(), row);
            if (at == below.end() || *at != row) throw std::runtime_error(who + ": bad supernode");
            blk[at - below.begin()] = static_cast<S>(v[k]);
          }
        }
      }
    }
    n_ = n, first_end_ = first_end, second_end_ = second_end;
    inv_d_.resize(static_cast<std::size_t>(n));
    for (int i = 0; i < n; ++i) inv_d_[static_cast<std::size_t>(i)] = static_cast<S>(1.0 / d[i]);
    // the nodes of each block: [0, node_a), [node_a, node_b), [node_b, end)
    node_a_ = node_b_ = 0;
    for (const auto& s : nodes_) {
      if (s.first < first_end) node_a_++;
      if (s.first < second_end) node_b_++;
    }
    sep_acc_.assign(static_cast<std::size_t>(n - second_end), S(0));
    for (auto& t : tmp_) t.assign(tmax, S(0));
    factor_entries_ = static_cast<std::size_t>(L.nonZeros());
  }

  int size() const noexcept { return n_; }
  /// Entries of L (Eigen's count, the diagonal included) and supernodes.
  std::size_t factor_entries() const noexcept { return factor_entries_; }
  std::size_t supernodes() const noexcept { return nodes_.size(); }
  std::size_t stored_values() const noexcept { return values_.size(); }

  /// x = A^-1 x in place (size() values, elimination order), the two blocks on the
  /// pool's two first shares when it has some (the same bits with any pool or none).
  /// No allocation.
  void solve(S* x, const Pool* pool = nullptr) noexcept {
    std::fill(sep_acc_.begin(), sep_acc_.end(), S(0));
    auto fwd = [&](std::size_t b, std::size_t e, int) {
      for (std::size_t blk = b; blk < e; ++blk)
        if (blk == 0)
          forward(0, node_a_, x, nullptr, 0);
        else
          forward(node_a_, node_b_, x, sep_acc_.data(), 1);
    };
    detail::parallel_for(pool, 2, 1, fwd);
    for (int i = second_end_; i < n_; ++i) x[i] += sep_acc_[static_cast<std::size_t>(i - second_end_)];
    forward(node_b_, nodes_.size(), x, nullptr, 0);
    for (int i = 0; i < n_; ++i) x[i] *= inv_d_[static_cast<std::size_t>(i)];
    backward(node_b_, nodes_.size(), x, 0);
    auto bwd = [&](std::size_t b, std::size_t e, int) {
      for (std::size_t blk = b; blk < e; ++blk)
        if (blk == 0)
          backward(0, node_a_, x, 0);
        else
          backward(node_a_, node_b_, x, 1);
    };
    detail::parallel_for(pool, 2, 1, bwd);
  }

 private:
  struct Node {
    int first, width, m;
    int pad;
    std::size_t values, rows;
  };

  // L y = x over nodes [a, b): x[rows >= second_end_] updates go to acc (when given)
  void forward(std::size_t a, std::size_t b, S* x, S* acc, int slot) noexcept {
    S* t = tmp_[static_cast<std::size_t>(slot)].data();
    for (std::size_t q = a; q < b; ++q) {
      const Node& s = nodes_[q];
      const S* tri = values_.data() + s.values;
      const S* blk = tri + static_cast<std::size_t>(s.width) * s.width;
      S* xs = x + s.first;
      const int w = s.width, m = s.m;
      for (int c = 0; c < w; ++c) {
        const S v = xs[c];
        const S* col = tri + static_cast<std::size_t>(c) * w;
        for (int i = c + 1; i < w; ++i) xs[i] -= col[i] * v;
      }
      if (m == 0) continue;
      // t = B xs, four columns per pass over t
      int c = 0;
      if (w >= 4) {
        for (; c + 4 <= w; c += 4) {
          const S v0 = xs[c], v1 = xs[c + 1], v2 = xs[c + 2], v3 = xs[c + 3];
          const S* b0 = blk + static_cast<std::size_t>(c) * m;
          const S *b1 = b0 + m, *b2 = b1 + m, *b3 = b2 + m;
          if (c == 0)
            for (int k = 0; k < m; ++k) t[k] = ((b0[k] * v0 + b1[k] * v1) + b2[k] * v2) + b3[k] * v3;
          else
            for (int k = 0; k < m; ++k) t[k] += ((b0[k] * v0 + b1[k] * v1) + b2[k] * v2) + b3[k] * v3;
        }
      } else {
        for (int k = 0; k < m; ++k) t[k] = S(0);
      }
      for (; c < w; ++c) {
        const S v = xs[c];
        const S* col = blk + static_cast<std::size_t>(c) * m;
        for (int k = 0; k < m; ++k) t[k] += col[k] * v;
      }
      const int* r = rows_.data() + s.rows;
      if (acc) {
        int k = 0;
        for (; k < m && r[k] < second_end_; ++k) x[r[k]] -= t[k];
        for (; k < m; ++k) acc[r[k] - second_end_] -= t[k];
      } else {
        for (int k = 0; k < m; ++k) x[r[k]] -= t[k];
      }
    }
  }

  // L^T x = y over nodes [a, b), last node first
  void backward(std::size_t a, std::size_t b, S* x, int slot) noexcept {
    S* g = tmp_[static_cast<std::size_t>(slot)].data();
    for (std::size_t q = b; q-- > a;) {
      const Node& s = nodes_[q];
      const S* tri = values_.data() + s.values;
      const S* blk = tri + static_cast<std::size_t>(s.width) * s.width;
      S* xs = x + s.first;
      const int w = s.width, m = s.m;
      if (m > 0) {
        const int* r = rows_.data() + s.rows;
        for (int k = 0; k < m; ++k) g[k] = x[r[k]];
        int c = 0;
        for (; c + 4 <= w; c += 4) dot4(blk + static_cast<std::size_t>(c) * m, m, g, xs + c);
        for (; c < w; ++c) xs[c] -= dot(blk + static_cast<std::size_t>(c) * m, g, m);
      }
      for (int c = w - 1; c >= 0; --c) {
        const S* col = tri + static_cast<std::size_t>(c) * w;
        xs[c] -= dot(col + c + 1, xs + c + 1, w - c - 1);
      }
    }
  }

  // a dot product in 8 partial sums (lanes k mod 8) added in a fixed order: the same
  // bits on any machine for the same S
  static S dot(const S* a, const S* b, int m) noexcept {
    using V = Eigen::Array<S, 4, 1>;
    V p = V::Zero(), q = V::Zero();
    int k = 0;
    for (; k + 8 <= m; k += 8) {
      p += Eigen::Map<const V>(a + k) * Eigen::Map<const V>(b + k);
      q += Eigen::Map<const V>(a + k + 4) * Eigen::Map<const V>(b + k + 4);
    }
    for (int l = 0; k < m; ++k, ++l) (l < 4 ? p[l] : q[l - 4]) += a[k] * b[k];
    return ((p[0] + p[1]) + (p[2] + p[3])) + ((q[0] + q[1]) + (q[2] + q[3]));
  }

  // y[0..4) -= the dot products of the four columns a, a + m, a + 2m, a + 3m with b,
  // each in 4 partial sums (lanes k mod 4, SIMD registers) added in a fixed order
  static void dot4(const S* a, int m, const S* b, S* y) noexcept {
    using V = Eigen::Array<S, 4, 1>;
    V p0 = V::Zero(), p1 = V::Zero(), p2 = V::Zero(), p3 = V::Zero();
    const S *a0 = a, *a1 = a + m, *a2 = a + 2 * m, *a3 = a + 3 * m;
    int k = 0;
    for (; k + 4 <= m; k += 4) {
      const V v = Eigen::Map<const V>(b + k);
      p0 += Eigen::Map<const V>(a0 + k) * v;
      p1 += Eigen::Map<const V>(a1 + k) * v;
      p2 += Eigen::Map<const V>(a2 + k) * v;
      p3 += Eigen::Map<const V>(a3 + k) * v;
    }
    for (int l = 0; k < m; ++k, ++l) {
      const S v = b[k];
      p0[l] += a0[k] * v, p1[l] += a1[k] * v, p2[l] += a2[k] * v, p3[l] += a3[k] * v;
    }
    y[0] -= (p0[0] + p0[1]) + (p0[2] + p0[3]);
    y[1] -= (p1[0] + p1[1]) + (p1[2] + p1[3]);
    y[2] -= (p2[0] + p2[1]) + (p2[2] + p2[3]);
    y[3] -= (p3[0] + p3[1]) + (p3[2] + p3[3]);
  }

  // the amalgamation's bounds: stored <= kRelax x own entries + kSlack (measured at the
  // ELT case, 4453 actuators: 1.15 and 32 gave the fastest solve of the settings tried,
  // 1.0/0 (fundamental supernodes only) 1.6x slower, 1.6/64 1.2x slower)
  static constexpr double kRelax = 1.15, kSlack = 32;
  int n_ = 0, first_end_ = 0, second_end_ = 0;
  std::size_t node_a_ = 0, node_b_ = 0, factor_entries_ = 0;
  std::vector<Node> nodes_;
  std::vector<S> values_, inv_d_, sep_acc_;
  std::vector<int> rows_;
  std::vector<S> tmp_[2];
};

}  // namespace fwfs
