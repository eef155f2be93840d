// fwfs/reduce.hpp -- sums of the real-time kernels over independent partial sums.
//
// A sum s += x_i in one accumulator is a chain of dependent additions: each waits for
// the previous one (4 cycles of latency for addsd, addss), so the pointwise passes that
// also return a norm (the residual's ||s - I||_W^2, the derivative's ||I'h||_W^2, NOPE's
// ||g||^2) ran at a quarter of the machine's throughput or less, and the compiler may
// not reorder them itself (that would change the rounding). lane_sum keeps kLanes
// independent double accumulators, lane j summing the terms i = j mod kLanes, and adds
// them at the end: the chains interleave and vectorise; blocked_sum splits a pass that
// writes an array and sums over it into a plain vectorised pass and such a sum, block
// by block, while the block is in L1. The result is the same sum in
// another order, in double: it differs from a left-to-right double sum by rounding only
// (at most ~ n eps_64 sum |x_i| either way).
#pragma once

#include <cstddef>

#include "pool.hpp"

namespace fwfs::detail {

/// Independent partial sums of lane_sum.
constexpr std::size_t kLanes = 8;

/// sum_{i0 <= i < i1} term(i) in double over kLanes partial sums, lane j summing the
/// terms i - i0 = j mod kLanes. term should only read (the compiler vectorises such a
/// sum; one that also stores may alias its inputs and stays scalar: see blocked_sum).
/// Acc: the lanes' type (double by default; blocked_sum<float> keeps a float pass's
/// overflow behaviour: its block sums overflow to inf as a float sum does).
template <class Acc = double, class Term>
inline Acc lane_sum(std::size_t i0, std::size_t i1, Term&& term) noexcept {
  Acc lanes[kLanes] = {};
  std::size_t i = i0;
  for (; i + kLanes <= i1; i += kLanes)
    for (std::size_t j = 0; j < kLanes; ++j) lanes[j] += Acc(term(i + j));
  Acc tail = 0;
  for (; i < i1; ++i) tail += Acc(term(i));
  // pairwise: ((0 + 1) + (2 + 3)) + ((4 + 5) + (6 + 7))
  for (std::size_t w = kLanes / 2; w > 0; w /= 2)
    for (std::size_t j = 0; j < w; ++j) lanes[j] += lanes[j + w];
  return lanes[0] + tail;
}

/// Elements per block of blocked_sum: its outputs are read back from L1 (1 KiB of float).
/// Also the grain of every pass split over a pool with such sums (a share takes whole
/// blocks): 256 rather than 1024 so that a pass over the pupil (~4300 pixels at the ELT
/// case: 17 blocks, not 5) splits 8 / 9 instead of 2 / 3 over two threads (measured with
/// bench/nope_split.cpp: the loop's waits at NOPE's 55 barriers 31 -> 24 us a call; one
/// thread unchanged).
constexpr std::size_t kSumBlock = 256;

/// A pointwise pass with a sum of its outputs, block by block: write(b0, b1) computes
/// elements [b0, b1) of the pass (a plain loop, vectorised with the compiler's alias
/// checks), then lane_sum adds term(i) over the block (term reads what write wrote,
/// still in L1). Returns the sum in double.
/// Acc: the type of the block sums' lanes (see lane_sum); the blocks add up in double.
template <class Acc = double, class Write, class Term>
inline double blocked_sum(std::size_t n, Write&& write, Term&& term) noexcept {
  double total = 0;
  for (std::size_t b0 = 0; b0 < n; b0 += kSumBlock) {
    const std::size_t b1 = b0 + kSumBlock < n ? b0 + kSumBlock : n;
    write(b0, b1);
    total += double(lane_sum<Acc>(b0, b1, term));
  }
  return total;
}

/// Block partial sums a parallel_blocked_sum over n elements needs.
constexpr std::size_t sum_blocks(std::size_t n) noexcept { return (n + kSumBlock - 1) / kSumBlock; }

/// blocked_sum over the pool's shares: each share does whole blocks of kSumBlock (the
/// split's grain), writing block k's sum into partials[k] (sum_blocks(n) doubles); the
/// caller adds them in block order. The same blocks, summed in the same order, as
/// blocked_sum: the result is bitwise that of blocked_sum, with any pool or none.
template <class Acc = double, class Write, class Term>
inline double parallel_blocked_sum(const Pool* pool, std::size_t n, double* partials, Write&& write,
                                   Term&& term) noexcept {
  parallel_for(pool, n, kSumBlock, [&](std::size_t begin, std::size_t end, int) {
    for (std::size_t b0 = begin; b0 < end; b0 += kSumBlock) {
      const std::size_t b1 = b0 + kSumBlock < end ? b0 + kSumBlock : end;
      write(b0, b1);
      partials[b0 / kSumBlock] = double(lane_sum<Acc>(b0, b1, term));
    }
  });
  double total = 0;
  for (std::size_t k = 0, blocks = sum_blocks(n); k < blocks; ++k) total += partials[k];
  return total;
}

/// blocked_sum's sum fed in runs: add(i0, i1, term) takes the terms of elements
/// [i0, i1), the runs in increasing order and adjacent (the first at 0, each the end of
/// the one before), e.g. the rows of an array handed out by a transform's copy-out hook
/// (fft.hpp, CopyStore); total() after the last run (elements [0, n)). Each block of
/// kSumBlock elements is summed as lane_sum sums it (lane j taking the terms at
/// i - b0 = j mod kLanes, in increasing order, the block's last n mod kLanes elements of a
/// short last block in `tail`), and the blocks in order: the same bits as
/// blocked_sum(n, .., term) and parallel_blocked_sum with any pool.
template <class Acc = double>
class RunningBlockedSum {
 public:
  explicit RunningBlockedSum(std::size_t n) noexcept : n_(n) { open(0); }

  template <class Term>
#if defined(__GNUC__)
  __attribute__((always_inline))  // inside a transform's copy-out hook: its loop then sees the hook's arrays
#endif
  inline void add(std::size_t i0, std::size_t i1, Term&& term) noexcept {
    while (i0 < i1) {
      const std::size_t e = i1 < b1_ ? i1 : b1_;
      const std::size_t le = e < full_ ? e : full_;  // [i0, le): the lanes; [.., e): the tail
      // the lanes in locals (members could alias what term writes: the loop would not vectorise)
      Acc lanes[kLanes];
      for (std::size_t j = 0; j < kLanes; ++j) lanes[j] = lanes_[j];
      Acc tail = tail_;
      std::size_t i = i0;
      for (; i < le && (i - b0_) % kLanes != 0; ++i) lanes[(i - b0_) % kLanes] += Acc(term(i));
      for (; i + kLanes <= le; i += kLanes)
        for (std::size_t j = 0; j < kLanes; ++j) lanes[j] += Acc(term(i + j));
      for (; i < le; ++i) lanes[(i - b0_) % kLanes] += Acc(term(i));
      for (; i < e; ++i) tail += Acc(term(i));
      for (std::size_t j = 0; j < kLanes; ++j) lanes_[j] = lanes[j];
      tail_ = tail;
      i0 = e;
      if (i0 == b1_) close();
    }
  }

  /// The sum of the terms of [0, n).
  double total() const noexcept { return total_; }

 private:
  void open(std::size_t b0) noexcept {
    b0_ = b0;
    b1_ = b0 + kSumBlock < n_ ? b0 + kSumBlock : n_;
    full_ = b0 + (b1_ - b0) / kLanes * kLanes;
    for (auto& l : lanes_) l = Acc(0);
    tail_ = Acc(0);
  }
  void close() noexcept {
    for (std::size_t w = kLanes / 2; w > 0; w /= 2)
      for (std::size_t j = 0; j < w; ++j) lanes_[j] += lanes_[j + w];
    total_ += double(lanes_[0] + tail_);
    if (b1_ < n_) open(b1_);
  }

  std::size_t n_, b0_ = 0, b1_ = 0, full_ = 0;
  Acc lanes_[kLanes] = {};
  Acc tail_ = Acc(0);
  double total_ = 0;
};

}  // namespace fwfs::detail
