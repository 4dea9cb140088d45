#pragma once
// Point clouds and ragged batches of them. A point is Width consecutive scalars: xyz (Width 3) or xyz+rgb
// (Width 6, colours in [0, 1]). A batch is one flat row-major buffer of all points plus CSR offsets
// (offsets[b]..offsets[b+1] are the points of cloud b), so observations of different sizes need no padding.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <span>
#include <utility>
#include <vector>

#include "pprl/core/error.hpp"

namespace pprl {

/// Index type of points, centres and offsets.
using Index = std::int64_t;

namespace detail {
template <int Width>
constexpr void check_width() {
  static_assert(Width == 3 || Width == 6, "a point is xyz (Width 3) or xyz+rgb (Width 6)");
}
}  // namespace detail

/// Non-owning view of one cloud: n points of Width scalars each, row-major.
template <int Width, class Scalar = float>
struct CloudView {
  static constexpr int width = Width;
  using scalar_type = Scalar;
  const Scalar* data = nullptr;
  Index n = 0;

  /// Number of points.
  Index size() const { return n; }
  /// Pointer to point i (Width scalars).
  const Scalar* point(Index i) const { return data + i * Width; }
  /// Coordinate c (0..Width-1) of point i.
  Scalar operator()(Index i, int c) const { return data[i * Width + c]; }
};

/// An owned cloud (the result of preprocessing steps).
template <int Width, class Scalar = float>
class PointCloud {
 public:
  static constexpr int width = Width;
  using scalar_type = Scalar;
  PointCloud() { detail::check_width<Width>(); }
  /// Takes a row-major buffer whose size must be a multiple of Width.
  explicit PointCloud(std::vector<Scalar> values) : values_(std::move(values)) {
    require<ShapeError>(values_.size() % Width == 0, "PointCloud: buffer of ", values_.size(),
                        " scalars is not a multiple of the point width ", Width);
  }
  /// Copies a view.
  explicit PointCloud(CloudView<Width, Scalar> v) : values_(v.data, v.data + v.n * Width) {}

  Index size() const { return static_cast<Index>(values_.size() / Width); }
  bool empty() const { return values_.empty(); }
  const Scalar* data() const { return values_.data(); }
  Scalar* data() { return values_.data(); }
  Scalar* point(Index i) { return values_.data() + i * Width; }
  const Scalar* point(Index i) const { return values_.data() + i * Width; }
  Scalar& operator()(Index i, int c) { return values_[static_cast<std::size_t>(i * Width + c)]; }
  Scalar operator()(Index i, int c) const { return values_[static_cast<std::size_t>(i * Width + c)]; }
  /// Appends one point (Width scalars).
  void push_back(const Scalar* p) { values_.insert(values_.end(), p, p + Width); }
  void reserve(Index n) { values_.reserve(static_cast<std::size_t>(n * Width)); }
  std::vector<Scalar>& values() { return values_; }
  const std::vector<Scalar>& values() const { return values_; }
  CloudView<Width, Scalar> view() const { return {values_.data(), size()}; }
  operator CloudView<Width, Scalar>() const { return view(); }

 private:
  std::vector<Scalar> values_;
};

/// Non-owning view of a ragged batch: the flat point buffer and B+1 offsets.
template <int Width, class Scalar = float>
struct CloudBatchView {
  static constexpr int width = Width;
  using scalar_type = Scalar;
  const Scalar* data = nullptr;
  std::span<const Index> offsets;  // B+1 entries

  /// Number of clouds.
  Index size() const { return offsets.empty() ? 0 : static_cast<Index>(offsets.size()) - 1; }
  /// Total number of points.
  Index total_points() const { return offsets.empty() ? 0 : offsets.back(); }
  /// Number of points of cloud b.
  Index cloud_size(Index b) const { return offsets[b + 1] - offsets[b]; }
  /// View of cloud b.
  CloudView<Width, Scalar> cloud(Index b) const { return {data + offsets[b] * Width, cloud_size(b)}; }
  /// Largest cloud.
  Index max_cloud_size() const {
    Index m = 0;
    for (Index b = 0; b < size(); ++b) m = std::max(m, cloud_size(b));
    return m;
  }
};

/// Checks the CSR structure: offsets[0] == 0, non-decreasing, last == total points; with allow_empty false
/// (the default), every cloud has at least one point. Cheap: O(B).
template <int Width, class Scalar>
void validate_structure(CloudBatchView<Width, Scalar> batch, bool allow_empty = false) {
  require(!batch.offsets.empty(), "cloud batch: offsets must have B+1 entries, got none");
  require(batch.offsets[0] == 0, "cloud batch: offsets[0] must be 0, got ", batch.offsets[0]);
  for (Index b = 0; b < batch.size(); ++b) {
    require(batch.offsets[b + 1] >= batch.offsets[b], "cloud batch: offsets not monotone at cloud ", b,
            " (offsets[", b, "] = ", batch.offsets[b], ", offsets[", b + 1, "] = ", batch.offsets[b + 1], ")");
    require(allow_empty || batch.offsets[b + 1] > batch.offsets[b], "cloud batch: cloud ", b, " has zero points");
  }
}

/// Checks the values of one cloud: finite coordinates, and colours in [0, 1] for Width 6. `cloud_index` only
/// names the cloud in the message. O(N).
template <int Width, class Scalar>
void validate_values(CloudView<Width, Scalar> cloud, Index cloud_index = 0) {
  static constexpr const char* names[6] = {"x", "y", "z", "r", "g", "b"};
  for (Index i = 0; i < cloud.n; ++i) {
    const Scalar* p = cloud.point(i);
    for (int c = 0; c < 3; ++c) {
      if (!std::isfinite(p[c]))
        throw InvalidArgument(detail::cat("cloud ", cloud_index, ": point ", i, " has a ",
                                          std::isnan(p[c]) ? "NaN" : "infinite", " coordinate (", names[c], ")"));
    }
    for (int c = 3; c < Width; ++c) {
      if (!(p[c] >= Scalar(0) && p[c] <= Scalar(1)))
        throw InvalidArgument(detail::cat("cloud ", cloud_index, ": point ", i, " has colour ", names[c], " = ",
                                          p[c], " outside [0, 1]"));
    }
  }
}

/// Full validation of a batch: structure, then every point's values.
template <int Width, class Scalar>
void validate(CloudBatchView<Width, Scalar> batch, bool allow_empty = false) {
  validate_structure(batch, allow_empty);
  for (Index b = 0; b < batch.size(); ++b) validate_values(batch.cloud(b), b);
}

/// An owned ragged batch of clouds.
template <int Width, class Scalar = float>
class CloudBatch {
 public:
  static constexpr int width = Width;
  using scalar_type = Scalar;

  CloudBatch() : offsets_{0} { detail::check_width<Width>(); }
  /// Takes a flat buffer and B+1 offsets; checks sizes and the CSR structure (not the values: call validate()).
  CloudBatch(std::vector<Scalar> values, std::vector<Index> offsets)
      : values_(std::move(values)), offsets_(std::move(offsets)) {
    detail::check_width<Width>();
    require<ShapeError>(values_.size() % Width == 0, "cloud batch: buffer of ", values_.size(),
                        " scalars is not a multiple of the point width ", Width);
    validate_structure(view());
    require<ShapeError>(offsets_.back() == static_cast<Index>(values_.size() / Width), "cloud batch: offsets end at ",
                        offsets_.back(), " points but the buffer holds ", values_.size() / Width);
  }

  /// Appends a cloud (copied).
  void push_back(CloudView<Width, Scalar> cloud) {
    values_.insert(values_.end(), cloud.data, cloud.data + cloud.n * Width);
    offsets_.push_back(offsets_.back() + cloud.n);
  }
  /// Appends a cloud of n points and returns where to write its n * Width values.
  Scalar* append_cloud(Index n) {
    require(n >= 0 && n <= std::numeric_limits<Index>::max() / Width - offsets_.back(), "cloud batch: a cloud cannot have ",
            n, " points");
    const std::size_t at = values_.size();
    values_.resize(at + static_cast<std::size_t>(n * Width));
    offsets_.push_back(offsets_.back() + n);
    return values_.data() + at;
  }
  void clear() {
    values_.clear();
    offsets_.assign(1, 0);
  }

  Index size() const { return static_cast<Index>(offsets_.size()) - 1; }
  Index total_points() const { return offsets_.back(); }
  Index cloud_size(Index b) const { return offsets_[b + 1] - offsets_[b]; }
  CloudView<Width, Scalar> cloud(Index b) const { return view().cloud(b); }
  const Scalar* data() const { return values_.data(); }
  const std::vector<Index>& offsets() const { return offsets_; }
  const std::vector<Scalar>& values() const { return values_; }
  CloudBatchView<Width, Scalar> view() const { return {values_.data(), std::span<const Index>(offsets_)}; }
  operator CloudBatchView<Width, Scalar>() const { return view(); }
  /// Full validation (structure and values); throws pprl::InvalidArgument naming the cloud and the point.
  void validate() const { pprl::validate(view()); }

 private:
  std::vector<Scalar> values_;
  std::vector<Index> offsets_;
};

}  // namespace pprl
