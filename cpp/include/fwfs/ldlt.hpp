// fwfs/ldlt.hpp -- a sparse symmetric positive-definite system factorised once
// (Eigen's SimplicialLDLT, A = P^T L D L^T P) and solved without allocation: the
// solves of the real-time path (the mirror's least-squares fit, NOPE's commands fit)
// write into buffers made at construction.
#pragma once

#include <Eigen/Core>
#include <Eigen/Sparse>
#include <Eigen/SparseCholesky>

#include <stdexcept>
#include <string>

namespace fwfs {

class SparseLdlt {
 public:
  SparseLdlt() = default;
  /// Factorises the SPD matrix A (n x n); `who` names the system in the error thrown
  /// when the factorisation fails.
  SparseLdlt(const Eigen::SparseMatrix<double>& A, const std::string& who) { compute(A, who); }

  void compute(const Eigen::SparseMatrix<double>& A, const std::string& who) {
    ldlt_.compute(A);
    if (ldlt_.info() != Eigen::Success) throw std::runtime_error(who + ": the matrix could not be factorised");
    inv_d_ = ldlt_.vectorD().cwiseInverse();  // vectorD() returns a copy: taken once, here
    tmp_.resize(A.rows());
  }

  Eigen::Index size() const noexcept { return tmp_.size(); }

  /// x = A^-1 b (b and x of size(); they may alias). No allocation.
  void solve(const double* b, double* x) noexcept {
    // x = P^T L^-T D^-1 L^-1 P b, written out so that nothing is allocated
    const auto& perm = ldlt_.permutationP().indices();
    const Eigen::Index n = tmp_.size();
    for (Eigen::Index i = 0; i < n; ++i) tmp_[perm[i]] = b[i];
    ldlt_.matrixL().solveInPlace(tmp_);
    tmp_.array() *= inv_d_.array();
    ldlt_.matrixU().solveInPlace(tmp_);
    for (Eigen::Index i = 0; i < n; ++i) x[i] = tmp_[perm[i]];
  }

 private:
  Eigen::SimplicialLDLT<Eigen::SparseMatrix<double>> ldlt_;
  Eigen::VectorXd inv_d_, tmp_;
};

}  // namespace fwfs
