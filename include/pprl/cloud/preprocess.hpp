#pragma once
// Preprocessing of single clouds, following the PointPatchRL appendix / ManiSkill pipeline: crop to a workspace
// box, voxel-grid downsampling, random subsampling to a point budget, static or per-cloud normalisation, target
// points appended as a coloured cube, and rigid transforms (e.g. camera to world frame). Every step takes a
// CloudView or a PointCloud of Width 3 (xyz) or 6 (xyz+rgb), returns a new PointCloud of the same Width and
// Scalar, and carries colours along for Width 6. Arithmetic is done in double and rounded to Scalar once at the
// end. Bad scalar arguments throw pprl::InvalidArgument naming the function and the argument; nothing is clamped.
#include <algorithm>
#include <array>
#include <cmath>
#include <concepts>
#include <cstdint>
#include <limits>
#include <numeric>
#include <unordered_map>
#include <utility>
#include <vector>

#include <Eigen/Core>
#include <Eigen/Geometry>

#include "pprl/cloud/batch.hpp"
#include "pprl/core/error.hpp"
#include "pprl/core/random.hpp"

namespace pprl {

/// Three doubles: a position, a size per axis or an RGB colour.
using Vec3d = std::array<double, 3>;

/// A CloudView or PointCloud of Width 3 or 6 with a floating-point Scalar (template deduction does not see the
/// PointCloud -> CloudView conversion, so the steps take any CloudLike and view it).
template <class C>
concept CloudLike = requires {
  C::width;
  typename C::scalar_type;
} && (C::width == 3 || C::width == 6) && std::floating_point<typename C::scalar_type> &&
                    std::convertible_to<const C&, CloudView<C::width, typename C::scalar_type>>;

/// The owned cloud a preprocessing step returns for an input of type C (same Width and Scalar).
template <CloudLike C>
using CloudOf = PointCloud<C::width, typename C::scalar_type>;

/// Axis-aligned box [lo, hi] per axis, both ends inclusive; bounds may be +-infinity to leave an axis open.
struct Box {
  Vec3d lo{};
  Vec3d hi{};
};

/// The centre and scale of a normalisation xyz' = (xyz - centre) / scale; undo it with denormalize().
struct Normalization {
  Vec3d centre{0.0, 0.0, 0.0};
  double scale = 1.0;
};

namespace detail {

inline constexpr const char* axis_names[3] = {"x", "y", "z"};
inline constexpr const char* colour_names[3] = {"r", "g", "b"};

/// Views a CloudLike as the CloudView of its Width and Scalar.
template <CloudLike C>
CloudView<C::width, typename C::scalar_type> as_view(const C& cloud) {
  return cloud;
}

/// Throws unless every component of v is finite; names the function and the argument.
inline void require_finite3(const Vec3d& v, const char* function, const char* argument) {
  for (std::size_t c = 0; c < 3; ++c)
    require(std::isfinite(v[c]), function, ": ", argument, "[", c, "] = ", v[c], " is not finite");
}

/// Throws unless value is finite and > 0.
inline void require_positive(double value, const char* function, const char* argument) {
  require(std::isfinite(value) && value > 0.0, function, ": ", argument, " must be finite and > 0, got ", value);
}

/// Integer voxel coordinates of one point.
struct VoxelKey {
  std::int64_t x = 0, y = 0, z = 0;
  bool operator==(const VoxelKey&) const = default;
};

/// splitmix64-style mixing of the three coordinates (consecutive voxels spread over the whole table).
struct VoxelKeyHash {
  static std::uint64_t mix(std::uint64_t z) {
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  }
  std::size_t operator()(const VoxelKey& k) const {
    std::uint64_t h = mix(static_cast<std::uint64_t>(k.x) + 0x9E3779B97F4A7C15ull);
    h = mix(h ^ (static_cast<std::uint64_t>(k.y) + 0x9E3779B97F4A7C15ull));
    h = mix(h ^ (static_cast<std::uint64_t>(k.z) + 0x9E3779B97F4A7C15ull));
    return static_cast<std::size_t>(h);
  }
};

/// Throws unless R is a rotation: finite, R^T R = I and det R = +1, both within 1e-6. `what` starts the message.
inline void require_rotation(const Eigen::Matrix3d& rotation, const char* what) {
  constexpr double tol = 1e-6;
  require(rotation.allFinite(), what, "entries are not all finite");
  const double orth = (rotation.transpose() * rotation - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff();
  require(orth <= tol, what, "rotation part is not orthonormal (max |R^T R - I| = ", orth, " > ", tol, ")");
  const double det = rotation.determinant();
  require(std::abs(det - 1.0) <= tol, what, "rotation part has determinant ", det, ", expected +1");
}

/// xyz' = R xyz + t for every point, colours copied; R and t already checked.
template <int Width, class Scalar>
PointCloud<Width, Scalar> apply_rigid(CloudView<Width, Scalar> v, const Eigen::Matrix3d& r, const Vec3d& t) {
  PointCloud<Width, Scalar> out(v);
  for (Index i = 0; i < v.n; ++i) {
    const Scalar* p = v.point(i);
    const double x = p[0], y = p[1], z = p[2];
    Scalar* q = out.point(i);
    for (int c = 0; c < 3; ++c)
      q[c] = static_cast<Scalar>(r(c, 0) * x + r(c, 1) * y + r(c, 2) * z + t[static_cast<std::size_t>(c)]);
  }
  return out;
}

}  // namespace detail

/// Keeps the points with box.lo <= xyz <= box.hi on every axis (inclusive on both ends, compared in double after
/// widening the point's coordinates), in input order. A point with a NaN coordinate is inside no box and is
/// dropped. Throws InvalidArgument for a NaN bound or lo > hi on an axis.
template <CloudLike Cloud>
CloudOf<Cloud> crop_box(const Cloud& cloud, const Box& box) {
  const auto v = detail::as_view(cloud);
  for (std::size_t c = 0; c < 3; ++c) {
    require(!std::isnan(box.lo[c]) && !std::isnan(box.hi[c]), "crop_box: bound on axis ", detail::axis_names[c],
            " is NaN (lo = ", box.lo[c], ", hi = ", box.hi[c], ")");
    require(box.lo[c] <= box.hi[c], "crop_box: lo > hi on axis ", detail::axis_names[c], " (lo = ", box.lo[c],
            ", hi = ", box.hi[c], ")");
  }
  CloudOf<Cloud> out;
  for (Index i = 0; i < v.n; ++i) {
    const auto* p = v.point(i);
    bool inside = true;
    for (std::size_t c = 0; c < 3; ++c) {
      const double x = p[c];
      inside = inside && x >= box.lo[c] && x <= box.hi[c];
    }
    if (inside) out.push_back(p);
  }
  return out;
}

/// crop_box with the box given as its two corners lo and hi (both inclusive).
template <CloudLike Cloud>
CloudOf<Cloud> crop_box(const Cloud& cloud, const Vec3d& lo, const Vec3d& hi) {
  return crop_box(cloud, Box{lo, hi});
}

/// One point per occupied voxel: voxel index floor(coord / voxel_size) per axis (in double, so -0.1 with size 1
/// is voxel -1); the point is the centroid of the voxel's points and, for Width 6, its colour the mean of their
/// colours (accumulated in double). Output order: voxels in order of the index of their first point in the input
/// (deterministic). Throws InvalidArgument for voxel_size <= 0 or non-finite, and for a point whose voxel index
/// is not finite or does not fit in 62 bits (a NaN/infinite coordinate, or a voxel far too small).
template <CloudLike Cloud>
CloudOf<Cloud> voxel_downsample(const Cloud& cloud, double voxel_size) {
  constexpr int width = Cloud::width;
  using Scalar = typename Cloud::scalar_type;
  const auto v = detail::as_view(cloud);
  detail::require_positive(voxel_size, "voxel_downsample", "voxel_size");
  constexpr double max_index = 0x1p62;

  std::unordered_map<detail::VoxelKey, std::size_t, detail::VoxelKeyHash> slot_of;
  slot_of.reserve(static_cast<std::size_t>(v.n));
  std::vector<std::array<double, static_cast<std::size_t>(width)>> sums;
  std::vector<Index> counts;
  for (Index i = 0; i < v.n; ++i) {
    const Scalar* p = v.point(i);
    std::int64_t idx[3];
    for (int c = 0; c < 3; ++c) {
      const double q = std::floor(static_cast<double>(p[c]) / voxel_size);
      require(std::isfinite(q) && std::abs(q) < max_index, "voxel_downsample: point ", i, " coordinate ",
              detail::axis_names[c], " = ", p[c], " gives voxel index ", q, " (not finite or beyond 2^62 with voxel_size ",
              voxel_size, ")");
      idx[c] = static_cast<std::int64_t>(q);
    }
    const auto [it, inserted] = slot_of.try_emplace(detail::VoxelKey{idx[0], idx[1], idx[2]}, sums.size());
    if (inserted) {
      sums.emplace_back();
      sums.back().fill(0.0);
      counts.push_back(0);
    }
    auto& s = sums[it->second];
    for (int c = 0; c < width; ++c) s[static_cast<std::size_t>(c)] += static_cast<double>(p[c]);
    ++counts[it->second];
  }

  CloudOf<Cloud> out;
  out.reserve(static_cast<Index>(sums.size()));
  for (std::size_t k = 0; k < sums.size(); ++k) {
    Scalar point[static_cast<std::size_t>(width)];
    for (int c = 0; c < width; ++c)
      point[c] = static_cast<Scalar>(sums[k][static_cast<std::size_t>(c)] / static_cast<double>(counts[k]));
    out.push_back(point);
  }
  return out;
}

/// At most max_points points: a copy in the same order when the cloud has <= max_points points, else max_points
/// distinct points drawn uniformly without replacement (partial Fisher-Yates with rng.below), output in
/// increasing order of their index in the input. Throws InvalidArgument for max_points <= 0.
template <CloudLike Cloud>
CloudOf<Cloud> random_subsample(const Cloud& cloud, Index max_points, Rng& rng) {
  const auto v = detail::as_view(cloud);
  require(max_points > 0, "random_subsample: max_points must be > 0, got ", max_points);
  if (v.n <= max_points) return CloudOf<Cloud>(v);
  std::vector<Index> idx(static_cast<std::size_t>(v.n));
  std::iota(idx.begin(), idx.end(), Index{0});
  Index* ids = idx.data();
  for (Index i = 0; i < max_points; ++i) {
    const auto j = i + static_cast<Index>(rng.below(static_cast<std::uint64_t>(v.n - i)));
    std::swap(ids[i], ids[j]);
  }
  std::sort(ids, ids + max_points);
  CloudOf<Cloud> out;
  out.reserve(max_points);
  for (Index i = 0; i < max_points; ++i) out.push_back(v.point(ids[i]));
  return out;
}

/// xyz' = (xyz - centre) / scale with a fixed centre and scale (e.g. the workspace), colours untouched. Throws
/// InvalidArgument for a non-finite centre or scale <= 0 or non-finite.
template <CloudLike Cloud>
CloudOf<Cloud> normalize_static(const Cloud& cloud, const Vec3d& centre, double scale) {
  using Scalar = typename Cloud::scalar_type;
  const auto v = detail::as_view(cloud);
  detail::require_finite3(centre, "normalize_static", "centre");
  detail::require_positive(scale, "normalize_static", "scale");
  CloudOf<Cloud> out(v);
  for (Index i = 0; i < v.n; ++i) {
    Scalar* q = out.point(i);
    for (std::size_t c = 0; c < 3; ++c) q[c] = static_cast<Scalar>((static_cast<double>(q[c]) - centre[c]) / scale);
  }
  return out;
}

/// Per-cloud normalisation: subtracts the mean xyz, then divides by the largest absolute coordinate (over all
/// three axes and all points) of the centred cloud, so xyz' lies in [-1, 1]. When that maximum is 0 (one point,
/// or all points equal) the cloud is only centred and `used.scale` is 1. Writes the centre and scale applied to
/// `used` (undo with denormalize). Throws InvalidArgument for an empty cloud or non-finite coordinates.
template <CloudLike Cloud>
CloudOf<Cloud> normalize_per_cloud(const Cloud& cloud, Normalization& used) {
  const auto v = detail::as_view(cloud);
  require(v.n > 0, "normalize_per_cloud: cloud is empty");
  Vec3d mean{0.0, 0.0, 0.0};
  for (Index i = 0; i < v.n; ++i)
    for (std::size_t c = 0; c < 3; ++c) mean[c] += static_cast<double>(v.point(i)[c]);
  for (std::size_t c = 0; c < 3; ++c) mean[c] /= static_cast<double>(v.n);
  double max_abs = 0.0;
  for (Index i = 0; i < v.n; ++i)
    for (std::size_t c = 0; c < 3; ++c) max_abs = std::max(max_abs, std::abs(static_cast<double>(v.point(i)[c]) - mean[c]));
  require(std::isfinite(mean[0]) && std::isfinite(mean[1]) && std::isfinite(mean[2]) && std::isfinite(max_abs),
          "normalize_per_cloud: cloud has non-finite coordinates (mean = (", mean[0], ", ", mean[1], ", ", mean[2],
          "))");
  used.centre = mean;
  used.scale = max_abs > 0.0 ? max_abs : 1.0;
  return normalize_static(v, used.centre, used.scale);
}

/// normalize_per_cloud without reporting the centre and scale.
template <CloudLike Cloud>
CloudOf<Cloud> normalize_per_cloud(const Cloud& cloud) {
  Normalization unused;
  return normalize_per_cloud(cloud, unused);
}

/// Undoes a normalisation: xyz = xyz' * n.scale + n.centre, colours untouched. Throws InvalidArgument for a
/// non-finite centre or a scale <= 0 or non-finite.
template <CloudLike Cloud>
CloudOf<Cloud> denormalize(const Cloud& cloud, const Normalization& n) {
  using Scalar = typename Cloud::scalar_type;
  const auto v = detail::as_view(cloud);
  detail::require_finite3(n.centre, "denormalize", "centre");
  detail::require_positive(n.scale, "denormalize", "scale");
  CloudOf<Cloud> out(v);
  for (Index i = 0; i < v.n; ++i) {
    Scalar* q = out.point(i);
    for (std::size_t c = 0; c < 3; ++c) q[c] = static_cast<Scalar>(static_cast<double>(q[c]) * n.scale + n.centre[c]);
  }
  return out;
}

/// Appends `count` target points uniform in the axis-aligned cube of edge `side` centred at `position`
/// (coordinate c = position[c] + side * (u - 0.5), u = rng.uniform(), drawn x, y, z per point), coloured
/// `colour` for Width 6 (ignored for Width 3). The paper marks the goal with 50 red points within +-0.07 m:
/// side 0.14, colour {1, 0, 0}. The input points come first, unchanged. Throws InvalidArgument for a non-finite
/// position, side <= 0 or non-finite, count < 0, or (Width 6) a colour component outside [0, 1].
template <CloudLike Cloud>
CloudOf<Cloud> append_target_points(const Cloud& cloud, const Vec3d& position, double side, Index count,
                                    const Vec3d& colour, Rng& rng) {
  constexpr int width = Cloud::width;
  using Scalar = typename Cloud::scalar_type;
  const auto v = detail::as_view(cloud);
  detail::require_finite3(position, "append_target_points", "position");
  detail::require_positive(side, "append_target_points", "side");
  require(count >= 0, "append_target_points: count must be >= 0, got ", count);
  if constexpr (width == 6) {
    for (std::size_t c = 0; c < 3; ++c)
      require(colour[c] >= 0.0 && colour[c] <= 1.0, "append_target_points: colour ", detail::colour_names[c], " = ",
              colour[c], " is outside [0, 1]");
  }
  CloudOf<Cloud> out(v);
  out.reserve(v.n + count);
  for (Index i = 0; i < count; ++i) {
    Scalar point[static_cast<std::size_t>(width)];
    for (std::size_t c = 0; c < 3; ++c) point[c] = static_cast<Scalar>(position[c] + side * (rng.uniform() - 0.5));
    for (int c = 3; c < width; ++c) point[c] = static_cast<Scalar>(colour[static_cast<std::size_t>(c - 3)]);
    out.push_back(point);
  }
  return out;
}

/// append_target_points for xyz clouds (Width 3), which carry no colour.
template <CloudLike Cloud>
  requires(Cloud::width == 3)
CloudOf<Cloud> append_target_points(const Cloud& cloud, const Vec3d& position, double side, Index count, Rng& rng) {
  return append_target_points(cloud, position, side, count, Vec3d{0.0, 0.0, 0.0}, rng);
}

/// xyz' = rotation * xyz + translation, colours untouched. Throws InvalidArgument ("rigid_transform: rotation is
/// not a rotation matrix: ...") unless rotation is orthonormal with det +1 within 1e-6, or for a non-finite
/// translation.
template <CloudLike Cloud>
CloudOf<Cloud> rigid_transform(const Cloud& cloud, const Eigen::Matrix3d& rotation, const Vec3d& translation) {
  detail::require_rotation(rotation, "rigid_transform: rotation is not a rotation matrix: ");
  detail::require_finite3(translation, "rigid_transform", "translation");
  return detail::apply_rigid(detail::as_view(cloud), rotation, translation);
}

/// rigid_transform with the rotation given as 9 doubles, row-major (rotation[3 * row + col]).
template <CloudLike Cloud>
CloudOf<Cloud> rigid_transform(const Cloud& cloud, const std::array<double, 9>& rotation, const Vec3d& translation) {
  const Eigen::Matrix3d r = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(rotation.data());
  return rigid_transform(cloud, r, translation);
}

/// xyz' = (transform * [xyz; 1]).head(3), colours untouched. Throws InvalidArgument ("rigid_transform: matrix is
/// not a rigid transform: ...") unless the last row is [0 0 0 1] and the upper-left 3x3 is orthonormal with
/// det +1, each within 1e-6, and the translation column is finite.
template <CloudLike Cloud>
CloudOf<Cloud> rigid_transform(const Cloud& cloud, const Eigen::Matrix4d& transform) {
  constexpr double tol = 1e-6;
  const char* what = "rigid_transform: matrix is not a rigid transform: ";
  const Eigen::RowVector4d last = transform.row(3);
  const double last_err = (last - Eigen::RowVector4d(0.0, 0.0, 0.0, 1.0)).cwiseAbs().maxCoeff();
  require(last_err <= tol, what, "last row is [", last(0), " ", last(1), " ", last(2), " ", last(3),
          "], expected [0 0 0 1]");
  detail::require_rotation(transform.topLeftCorner<3, 3>(), what);
  const Vec3d t{transform(0, 3), transform(1, 3), transform(2, 3)};
  for (std::size_t c = 0; c < 3; ++c)
    require(std::isfinite(t[c]), what, "translation column entry ", c, " = ", t[c], " is not finite");
  return detail::apply_rigid(detail::as_view(cloud), Eigen::Matrix3d(transform.topLeftCorner<3, 3>()), t);
}

/// rigid_transform with an Eigen isometry (its 4x4 matrix is checked as above).
template <CloudLike Cloud>
CloudOf<Cloud> rigid_transform(const Cloud& cloud, const Eigen::Isometry3d& transform) {
  return rigid_transform(cloud, Eigen::Matrix4d(transform.matrix()));
}

}  // namespace pprl
