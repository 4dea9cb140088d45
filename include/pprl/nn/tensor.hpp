#pragma once
// Storage for the neural layers: row-major Eigen matrices (rows = tokens x samples, columns = the compile-time
// feature width), named parameters with gradients, grow-only workspaces (no allocation once a layer has seen
// its largest batch), and the train/eval mode.
#include <Eigen/Core>
#include <xsimd/memory/xsimd_aligned_allocator.hpp>

#include <algorithm>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "pprl/core/error.hpp"
#include "pprl/core/parallel.hpp"

namespace pprl::nn {

/// Row-major dynamic matrix: the activation and parameter type.
template <class T>
using Mat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
/// A writable view of a contiguous row-major matrix.
template <class T>
using MatMap = Eigen::Map<Mat<T>>;
/// A read-only view of a contiguous row-major matrix.
template <class T>
using CMatMap = Eigen::Map<const Mat<T>>;
/// Input argument: binds to a Mat, a Map or a block of rows without copying.
template <class T>
using In = Eigen::Ref<const Mat<T>>;
/// Output argument.
template <class T>
using Out = Eigen::Ref<Mat<T>>;

/// Training (batch statistics, dropout) or evaluation (running statistics, no dropout).
enum class Mode { train, eval };

namespace detail {
class PackedWeight;  // pprl/nn/gemm.hpp
}

/// A weight's packing for inference: off by default; nn::Frozen switches it on for the weights of the model it
/// owns, and the layers' products then pack each weight into the GEMM's panel layout once (on first use, again
/// only if the blocking or the matmul precision changes) instead of on every call. Copying or moving a Param
/// never carries it: the copy starts off and unpacked, so a pack can only ever describe the weights of the
/// model that made it (which nn::Frozen keeps out of reach of writers).
class InferencePack {
 public:
  InferencePack() = default;
  InferencePack(const InferencePack&) noexcept {}
  InferencePack(InferencePack&&) noexcept {}
  InferencePack& operator=(const InferencePack&) noexcept {
    set_enabled(false);
    return *this;
  }
  InferencePack& operator=(InferencePack&&) noexcept {
    set_enabled(false);
    return *this;
  }
  bool enabled() const { return enabled_; }
  void set_enabled(bool on) {
    enabled_ = on;
    if (!on) packed_.reset();
  }
  /// The packed weight (created empty on first use; pprl/nn/gemm.hpp fills it).
  detail::PackedWeight& packed() const;

 private:
  bool enabled_ = false;
  mutable std::shared_ptr<detail::PackedWeight> packed_;  // shared_ptr: destructible where the type is incomplete
};

/// A trainable tensor: its value, its accumulated gradient and its PyTorch shape (a 1-D parameter of n values
/// is stored as a 1 x n matrix and has shape {n}).
template <class T>
struct Param {
  Mat<T> value;
  Mat<T> grad;
  std::vector<std::int64_t> shape;
  InferencePack pack;  ///< off unless the model is an nn::Frozen's (never copied)

  Param() = default;
  Param(Eigen::Index rows, Eigen::Index cols, std::vector<std::int64_t> torch_shape)
      : value(Mat<T>::Zero(rows, cols)), grad(Mat<T>::Zero(rows, cols)), shape(std::move(torch_shape)) {}
  /// A 2-D [rows, cols] parameter.
  static Param matrix(Eigen::Index rows, Eigen::Index cols) { return Param(rows, cols, {rows, cols}); }
  /// A 1-D parameter of n values.
  static Param vector(Eigen::Index n) { return Param(1, n, {n}); }
  void zero_grad() { grad.setZero(); }
  Eigen::Index size() const { return value.size(); }
};

/// A non-trainable tensor saved with the module (BatchNorm running statistics).
template <class T>
struct Buffer {
  Mat<T> value;
  std::vector<std::int64_t> shape;
  static Buffer vector(Eigen::Index n, T fill) { return {Mat<T>::Constant(1, n, fill), {n}}; }
};

/// A grow-only scratch area that hands out row-major views; it reallocates only when a larger view is asked
/// for than ever before, so steady-state forward/backward passes do not allocate. The storage is 64-byte
/// aligned: Eigen's vectorised reductions peel differently at other alignments, so results would otherwise
/// depend, in the last bit, on where the heap put the buffer.
template <class T>
class Workspace {
 public:
  /// A rows x cols view (contents unspecified).
  MatMap<T> view(Eigen::Index rows, Eigen::Index cols) {
    const auto n = static_cast<std::size_t>(rows * cols);
    if (storage_.size() < n) storage_.resize(n);
    return MatMap<T>(storage_.data(), rows, cols);
  }
  /// A pointer to at least n values (contents unspecified).
  T* data(std::size_t n) {
    if (storage_.size() < n) storage_.resize(n);
    return storage_.data();
  }
  const T* data() const { return storage_.data(); }
  std::size_t capacity() const { return storage_.size(); }

 private:
  std::vector<T, xsimd::aligned_allocator<T, 64>> storage_;
};

/// Calls f(r0, r1) on row ranges covering [0, rows) of a matrix with `cols` columns, one range per thread when
/// the matrix is big enough to repay a parallel region (kMinValuesPerThread per thread), else f(0, rows). For per-row
/// passes: each row's result does not depend on the cut. A "row" may also be a group of rows (a patch) with
/// `cols` its number of values.
template <class F>
void for_row_chunks(Eigen::Index rows, Eigen::Index cols, F&& f) {
  const std::int64_t min_rows = std::max<std::int64_t>(1, kMinValuesPerThread / std::max<Eigen::Index>(1, cols));
  parallel_chunks(rows, min_rows, 1, [&](std::int64_t r0, std::int64_t r1) { f(Eigen::Index(r0), Eigen::Index(r1)); });
}

/// Rows per block of the column reductions (bias and norm-weight gradients, BatchNorm statistics).
inline constexpr Eigen::Index kReduceBlockRows = 512;

/// Column sums that do not depend on the number of threads: the rows [0, rows) are cut into blocks of
/// kReduceBlockRows, add_rows(r0, r1, acc) adds the contribution of rows [r0, r1) of one block into acc (width
/// values, zeroed first), the blocks run on the team's threads when there are enough of them, and out (width
/// values) is set to the blocks' sums added in block order. add_rows is called once for each block, so it may
/// also write per-row results. `partials` is grow-only scratch (no allocation in steady state).
template <class Acc, class F>
void reduce_row_blocks(Eigen::Index rows, Eigen::Index width, Workspace<Acc>& partials, Acc* out, F&& add_rows) {
  const Eigen::Index blocks = (rows + kReduceBlockRows - 1) / kReduceBlockRows;
  std::fill(out, out + width, Acc(0));
  if (blocks == 0) return;
  Acc* part = partials.data(static_cast<std::size_t>(blocks * width));
  const std::int64_t min_blocks =
      std::max<std::int64_t>(1, kMinValuesPerThread / std::max<Eigen::Index>(1, kReduceBlockRows * width));
  parallel_chunks(blocks, min_blocks, 1, [&](std::int64_t b0, std::int64_t b1) {
    for (std::int64_t b = b0; b < b1; ++b) {
      Acc* acc = part + b * width;
      std::fill(acc, acc + width, Acc(0));
      add_rows(Eigen::Index(b * kReduceBlockRows), std::min<Eigen::Index>(rows, (b + 1) * kReduceBlockRows), acc);
    }
  });
  for (Eigen::Index b = 0; b < blocks; ++b)
    for (Eigen::Index c = 0; c < width; ++c) out[c] += part[b * width + c];
}

/// Scratch of the column reductions in double: the blocks' partial sums and the result.
struct ReduceScratch {
  Workspace<double> partials, sums;
};

/// The column sums of x (x.cols() values, in scratch), formed in double by reduce_row_blocks.
template <class T>
const double* column_sums(const Eigen::Ref<const Mat<T>>& x, ReduceScratch& scratch) {
  const Eigen::Index C = x.cols();
  double* s = scratch.sums.data(static_cast<std::size_t>(C));
  reduce_row_blocks<double>(x.rows(), C, scratch.partials, s, [&](Eigen::Index r0, Eigen::Index r1, double* acc) {
    Eigen::Map<Eigen::Array<double, 1, Eigen::Dynamic>> a(acc, C);
    for (Eigen::Index r = r0; r < r1; ++r) a += x.row(r).array().template cast<double>();
  });
  return s;
}

/// out (a row of x.cols() values) += the column sums of x (the bias gradients).
template <class T, class Row>
void add_column_sums(const Eigen::Ref<const Mat<T>>& x, Row&& out, ReduceScratch& scratch) {
  const double* s = column_sums<T>(x, scratch);
  for (Eigen::Index c = 0; c < x.cols(); ++c) out(c) += static_cast<T>(s[c]);
}

/// Checks a runtime shape against the expected one (ShapeError naming the layer and both shapes).
template <class M>
inline void check_shape(const M& m, Eigen::Index rows, Eigen::Index cols, const char* where) {
  if (m.rows() != rows || m.cols() != cols)
    throw ShapeError(pprl::detail::cat(where, ": expected a [", rows, " x ", cols, "] matrix, got [", m.rows(), " x ",
                                       m.cols(), "]"));
}
/// Checks the number of columns only.
template <class M>
inline void check_cols(const M& m, Eigen::Index cols, const char* where) {
  if (m.cols() != cols)
    throw ShapeError(pprl::detail::cat(where, ": expected ", cols, " features per row, got ", m.cols()));
}

}  // namespace pprl::nn
