#include <doctest/doctest.h>

#include <array>
#include <cmath>
#include <initializer_list>
#include <limits>
#include <numbers>
#include <set>
#include <type_traits>
#include <vector>

#include <Eigen/Geometry>

#include "pprl/cloud/preprocess.hpp"

using pprl::Box;
using pprl::CloudView;
using pprl::Index;
using pprl::InvalidArgument;
using pprl::Normalization;
using pprl::PointCloud;
using pprl::Rng;
using pprl::Vec3d;

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kInf = std::numeric_limits<double>::infinity();

// Builds a cloud from points written as Width numbers each.
template <int Width, class Scalar = float>
PointCloud<Width, Scalar> make_cloud(std::initializer_list<std::array<double, Width>> points) {
  std::vector<Scalar> values;
  for (const auto& p : points)
    for (double x : p) values.push_back(static_cast<Scalar>(x));
  return PointCloud<Width, Scalar>(std::move(values));
}

// Checks size and every value of a cloud against the expected points (within tol).
template <int Width, class Scalar>
void check_cloud(const PointCloud<Width, Scalar>& got,
                 std::type_identity_t<std::initializer_list<std::array<double, Width>>> expected, double tol = 0.0) {
  REQUIRE(got.size() == static_cast<Index>(expected.size()));
  Index i = 0;
  for (const auto& p : expected) {
    for (int c = 0; c < Width; ++c) {
      INFO("point ", i, " component ", c);
      const double g = static_cast<double>(got(i, c));
      const double e = p[static_cast<std::size_t>(c)];
      if (tol == 0.0)
        CHECK(g == e);
      else
        CHECK(std::abs(g - e) <= tol);
    }
    ++i;
  }
}

}  // namespace

// ------------------------------------------------------------------------------------------------ crop_box

TEST_CASE("crop_box keeps boundary points and drops those outside (Width 3)") {
  const auto cloud = make_cloud<3>({
      {0.0, 0.0, 0.0},    // lo corner: kept (inclusive)
      {1.0, 1.0, 1.0},    // hi corner: kept (inclusive)
      {0.5, 0.5, 0.5},    // inside
      {1.5, 0.5, 0.5},    // x too large
      {0.5, -0.25, 0.5},  // y too small
      {0.5, 0.5, 2.0},    // z too large
      {0.0, 1.0, 0.5},    // on two faces: kept
      {-0.0625, 0.0, 0.0} // just below lo in x
  });
  const Box box{{0.0, 0.0, 0.0}, {1.0, 1.0, 1.0}};
  const auto out = pprl::crop_box(cloud, box);
  check_cloud(out, {{0.0, 0.0, 0.0}, {1.0, 1.0, 1.0}, {0.5, 0.5, 0.5}, {0.0, 1.0, 0.5}});

  // The two-corner overload and a CloudView input give the same result.
  const CloudView<3> view = cloud.view();
  CHECK(pprl::crop_box(view, Vec3d{0.0, 0.0, 0.0}, Vec3d{1.0, 1.0, 1.0}).values() == out.values());

  // A box excluding everything gives an empty cloud; an empty cloud stays empty.
  CHECK(pprl::crop_box(cloud, Box{{5, 5, 5}, {6, 6, 6}}).empty());
  CHECK(pprl::crop_box(PointCloud<3>(), box).empty());
}

TEST_CASE("crop_box carries colours and accepts open (infinite) bounds (Width 6, double)") {
  const auto cloud = make_cloud<6, double>({
      {0.0, 0.0, 0.25, 1.0, 0.0, 0.0},
      {9.0, -9.0, 0.0, 0.0, 1.0, 0.0},   // z below 0.25: dropped
      {-9.0, 9.0, 0.5, 0.25, 0.5, 0.75},
  });
  const auto out = pprl::crop_box(cloud, Box{{-kInf, -kInf, 0.25}, {kInf, kInf, 0.5}});
  check_cloud(out, {{0.0, 0.0, 0.25, 1.0, 0.0, 0.0}, {-9.0, 9.0, 0.5, 0.25, 0.5, 0.75}});
}

TEST_CASE("crop_box drops points with NaN coordinates") {
  const auto cloud = make_cloud<3>({{0.5, 0.5, 0.5}, {kNaN, 0.5, 0.5}});
  check_cloud(pprl::crop_box(cloud, Box{{0, 0, 0}, {1, 1, 1}}), {{0.5, 0.5, 0.5}});
}

TEST_CASE("crop_box rejects bad boxes") {
  const auto cloud = make_cloud<3>({{0.5, 0.5, 0.5}});
  CHECK_THROWS_AS(pprl::crop_box(cloud, Box{{0, 1, 0}, {1, 0, 1}}), InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::crop_box(cloud, Box{{0, 1, 0}, {1, 0, 1}}), doctest::Contains("crop_box: lo > hi on axis y"),
                       InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::crop_box(cloud, Vec3d{0, 0, 2}, Vec3d{1, 1, 1}), doctest::Contains("axis z"),
                       InvalidArgument);
  CHECK_THROWS_AS(pprl::crop_box(cloud, Box{{kNaN, 0, 0}, {1, 1, 1}}), InvalidArgument);
  CHECK_THROWS_AS(pprl::crop_box(cloud, Box{{0, 0, 0}, {1, kNaN, 1}}), InvalidArgument);
  CHECK_NOTHROW(pprl::crop_box(cloud, Box{{1, 1, 1}, {1, 1, 1}}));  // degenerate box lo == hi is fine
}

// ------------------------------------------------------------------------------------------------ voxel_downsample

TEST_CASE("voxel_downsample averages points and colours per voxel, floor for negatives (Width 6)") {
  const auto cloud = make_cloud<6>({
      {0.25, 0.5, 0.75, 1.0, 0.0, 0.5},        // voxel (0,0,0)
      {-0.125, 0.5, 0.5, 0.0, 0.0, 1.0},       // voxel (-1,0,0): floor(-0.125) = -1, not 0
      {0.75, 0.25, 0.25, 0.0, 1.0, 0.0},       // voxel (0,0,0)
      {2.5, 0.5, 0.5, 0.5, 0.5, 0.5},          // voxel (2,0,0)
      {-0.875, 0.25, 0.75, 1.0, 1.0, 1.0},     // voxel (-1,0,0)
  });
  const auto out = pprl::voxel_downsample(cloud, 1.0);
  // Voxels in order of their first point: (0,0,0) [points 0, 2], (-1,0,0) [points 1, 4], (2,0,0) [point 3].
  check_cloud(out, {
                       {0.5, 0.375, 0.5, 0.5, 0.5, 0.25},
                       {-0.5, 0.375, 0.625, 0.5, 0.5, 1.0},
                       {2.5, 0.5, 0.5, 0.5, 0.5, 0.5},
                   });
}

TEST_CASE("voxel_downsample with voxel size 0.5 (Width 3)") {
  const auto cloud = make_cloud<3>({
      {0.25, 0.0, 0.0},   // voxel 0
      {0.5, 0.0, 0.0},    // voxel 1 (0.5 / 0.5 = 1 exactly)
      {-0.25, 0.0, 0.0},  // voxel -1
      {-0.5, 0.0, 0.0},   // voxel -1 (exact boundary)
      {0.0, 0.0, 0.0},    // voxel 0
      {0.25, -0.1, 0.0},  // y voxel -1 -> its own voxel
  });
  const auto out = pprl::voxel_downsample(cloud, 0.5);
  REQUIRE(out.size() == 4);
  check_cloud(out, {{0.125, 0.0, 0.0}, {0.5, 0.0, 0.0}, {-0.375, 0.0, 0.0}, {0.25, -0.1f, 0.0}});

  // A voxel large enough for everything gives the centroid; an empty cloud stays empty.
  const auto all = pprl::voxel_downsample(make_cloud<3>({{0, 0, 0}, {1, 2, 3}, {2, 4, 0}}), 100.0);
  check_cloud(all, {{1.0, 2.0, 1.0}});
  CHECK(pprl::voxel_downsample(PointCloud<3>(), 1.0).empty());
}

TEST_CASE("voxel_downsample rejects bad voxel sizes and non-finite points") {
  const auto cloud = make_cloud<3>({{0.5, 0.5, 0.5}});
  CHECK_THROWS_AS(pprl::voxel_downsample(cloud, 0.0), InvalidArgument);
  CHECK_THROWS_AS(pprl::voxel_downsample(cloud, -1.0), InvalidArgument);
  CHECK_THROWS_AS(pprl::voxel_downsample(cloud, kNaN), InvalidArgument);
  CHECK_THROWS_AS(pprl::voxel_downsample(cloud, kInf), InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::voxel_downsample(cloud, 0.0), doctest::Contains("voxel_downsample: voxel_size"),
                       InvalidArgument);
  CHECK_THROWS_AS(pprl::voxel_downsample(make_cloud<3>({{0, 0, 0}, {0, kNaN, 0}}), 1.0), InvalidArgument);
  CHECK_THROWS_AS(pprl::voxel_downsample(make_cloud<3>({{0, 0, 0}, {0, 0, kInf}}), 1.0), InvalidArgument);
  CHECK_THROWS_AS(pprl::voxel_downsample(make_cloud<3>({{1e30, 0, 0}}), 1e-30), InvalidArgument);  // index overflow
}

// ------------------------------------------------------------------------------------------------ random_subsample

namespace {
// 100 points, point i = (i, 2i, -i) and for Width 6 colour (i/128, 0.5, 1).
template <int Width>
PointCloud<Width> indexed_cloud(Index n) {
  PointCloud<Width> cloud;
  for (Index i = 0; i < n; ++i) {
    float p[6] = {float(i), float(2 * i), float(-i), float(i) / 128.0f, 0.5f, 1.0f};
    cloud.push_back(p);
  }
  return cloud;
}
}  // namespace

TEST_CASE("random_subsample picks exactly max_points distinct input points in index order") {
  const auto cloud = indexed_cloud<6>(100);
  Rng rng(42);
  const auto out = pprl::random_subsample(cloud, 10, rng);
  REQUIRE(out.size() == 10);
  std::set<Index> picked;
  Index previous = -1;
  for (Index i = 0; i < out.size(); ++i) {
    const auto idx = static_cast<Index>(out(i, 0));
    CHECK(idx >= 0);
    CHECK(idx < 100);
    CHECK(idx > previous);  // increasing original index order (implies distinct)
    previous = idx;
    picked.insert(idx);
    // The whole point (with its colour) is the input point.
    for (int c = 0; c < 6; ++c) CHECK(out(i, c) == cloud(idx, c));
  }
  CHECK(picked.size() == 10);

  // One fewer than the cloud: still all distinct.
  Rng rng2(7);
  const auto most = pprl::random_subsample(cloud, 99, rng2);
  std::set<float> xs;
  for (Index i = 0; i < most.size(); ++i) xs.insert(most(i, 0));
  CHECK(most.size() == 99);
  CHECK(xs.size() == 99);
}

TEST_CASE("random_subsample is reproducible per seed and differs across seeds") {
  const auto cloud = indexed_cloud<3>(1000);
  Rng a(123), b(123), c(124);
  const auto out_a = pprl::random_subsample(cloud, 50, a);
  const auto out_b = pprl::random_subsample(cloud, 50, b);
  const auto out_c = pprl::random_subsample(cloud, 50, c);
  CHECK(out_a.values() == out_b.values());
  CHECK(out_a.values() != out_c.values());
  // Consecutive draws from one generator differ too.
  CHECK(pprl::random_subsample(cloud, 50, a).values() != out_a.values());
}

TEST_CASE("random_subsample is uniform over indices") {
  // 10 points, 3 kept, 20000 seeded trials: each index is kept with probability 0.3.
  const auto cloud = indexed_cloud<3>(10);
  std::array<int, 10> hits{};
  Rng rng(2024);
  constexpr int trials = 20000;
  for (int t = 0; t < trials; ++t) {
    const auto out = pprl::random_subsample(cloud, 3, rng);
    for (Index i = 0; i < out.size(); ++i) ++hits[static_cast<std::size_t>(out(i, 0))];
  }
  for (int h : hits) CHECK(std::abs(h / double(trials) - 0.3) < 0.02);
}

TEST_CASE("random_subsample returns small clouds unchanged and draws nothing") {
  const auto cloud = make_cloud<6>({{3, 2, 1, 0.5, 0.25, 0}, {0, 1, 2, 1, 1, 1}, {-1, -2, -3, 0, 0, 0}});
  for (Index max_points : {Index{3}, Index{4}, Index{1000}}) {
    Rng rng(5), fresh(5);
    const auto out = pprl::random_subsample(cloud, max_points, rng);
    CHECK(out.values() == cloud.values());
    CHECK(rng() == fresh());
  }
  Rng rng(5);
  CHECK(pprl::random_subsample(PointCloud<3>(), 1, rng).empty());
}

TEST_CASE("random_subsample rejects max_points <= 0") {
  const auto cloud = indexed_cloud<3>(5);
  Rng rng(1);
  CHECK_THROWS_AS(pprl::random_subsample(cloud, 0, rng), InvalidArgument);
  CHECK_THROWS_AS(pprl::random_subsample(cloud, -3, rng), InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::random_subsample(cloud, 0, rng), doctest::Contains("random_subsample: max_points"),
                       InvalidArgument);
}

// ------------------------------------------------------------------------------------------------ normalisation

TEST_CASE("normalize_static shifts and scales xyz, colours untouched") {
  const auto cloud = make_cloud<6>({{1, 2, 3, 0.25, 0.5, 0.75}, {3, 2, 1, 1, 0, 0}});
  check_cloud(pprl::normalize_static(cloud, {1, 1, 1}, 2.0), {{0, 0.5, 1, 0.25, 0.5, 0.75}, {1, 0.5, 0, 1, 0, 0}});
  const auto xyz = make_cloud<3>({{-4, 0, 4}});
  check_cloud(pprl::normalize_static(xyz, {0, 0, 0}, 4.0), {{-1, 0, 1}});
  check_cloud(pprl::normalize_static(xyz, {-4, 0, 4}, 0.5), {{0, 0, 0}});
}

TEST_CASE("normalize_static rejects bad scale and centre") {
  const auto cloud = make_cloud<3>({{1, 2, 3}});
  CHECK_THROWS_AS(pprl::normalize_static(cloud, {0, 0, 0}, 0.0), InvalidArgument);
  CHECK_THROWS_AS(pprl::normalize_static(cloud, {0, 0, 0}, -1.0), InvalidArgument);
  CHECK_THROWS_AS(pprl::normalize_static(cloud, {0, 0, 0}, kNaN), InvalidArgument);
  CHECK_THROWS_AS(pprl::normalize_static(cloud, {0, 0, 0}, kInf), InvalidArgument);
  CHECK_THROWS_AS(pprl::normalize_static(cloud, {0, kNaN, 0}, 1.0), InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::normalize_static(cloud, {0, 0, 0}, 0.0), doctest::Contains("normalize_static: scale"),
                       InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::normalize_static(cloud, {0, 0, kInf}, 1.0),
                       doctest::Contains("normalize_static: centre[2]"), InvalidArgument);
}

TEST_CASE("normalize_per_cloud centres on the mean and divides by the max |coordinate|") {
  // Mean (1, 4/3, 0); centred (-1, -4/3, 0), (1, -4/3, 0), (0, 8/3, 0); max |coordinate| 8/3.
  const auto cloud = make_cloud<6>({{0, 0, 0, 1, 0, 0}, {2, 0, 0, 0, 1, 0}, {1, 4, 0, 0, 0, 1}});
  Normalization used;
  const auto out = pprl::normalize_per_cloud(cloud, used);
  check_cloud(out, {{-0.375, -0.5, 0, 1, 0, 0}, {0.375, -0.5, 0, 0, 1, 0}, {0, 1, 0, 0, 0, 1}}, 1e-6);
  CHECK(used.centre[0] == doctest::Approx(1.0));
  CHECK(used.centre[1] == doctest::Approx(4.0 / 3.0));
  CHECK(used.centre[2] == 0.0);
  CHECK(used.scale == doctest::Approx(8.0 / 3.0));

  // The variant without the out parameter gives the same cloud; denormalize undoes it.
  CHECK(pprl::normalize_per_cloud(cloud).values() == out.values());
  check_cloud(pprl::denormalize(out, used),
              {{0, 0, 0, 1, 0, 0}, {2, 0, 0, 0, 1, 0}, {1, 4, 0, 0, 0, 1}}, 1e-6);
  // Applying the reported normalisation statically gives the same cloud.
  CHECK(pprl::normalize_static(cloud, used.centre, used.scale).values() == out.values());
}

TEST_CASE("normalize_per_cloud: the largest coordinate may be negative, on any axis") {
  // Mean (0.25, 0, 0); centred x in {-0.25, 0.75}, z in {2, -4, 0}: the extreme is z = -4, so the scale is 4.
  const auto cloud = make_cloud<3>({{0, 0, 2}, {0, 0, 2}, {0, 0, -4}, {1, 0, 0}});
  Normalization used;
  const auto out = pprl::normalize_per_cloud(cloud, used);
  CHECK(used.scale == 4.0);
  check_cloud(out, {{-0.0625, 0, 0.5}, {-0.0625, 0, 0.5}, {-0.0625, 0, -1}, {0.1875, 0, 0}});
}

TEST_CASE("normalize_per_cloud only centres a single point or all-equal points") {
  Normalization used;
  const auto one = pprl::normalize_per_cloud(make_cloud<6>({{5, -3, 2, 0.5, 0.5, 0.5}}), used);
  check_cloud(one, {{0, 0, 0, 0.5, 0.5, 0.5}});
  CHECK(used.centre == Vec3d{5, -3, 2});
  CHECK(used.scale == 1.0);
  const auto same = pprl::normalize_per_cloud(make_cloud<3>({{1, 1, 1}, {1, 1, 1}}), used);
  check_cloud(same, {{0, 0, 0}, {0, 0, 0}});
  CHECK(used.scale == 1.0);
}

TEST_CASE("normalize_per_cloud and denormalize reject bad input") {
  CHECK_THROWS_AS(pprl::normalize_per_cloud(PointCloud<3>()), InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::normalize_per_cloud(PointCloud<6>()), doctest::Contains("normalize_per_cloud: cloud is empty"),
                       InvalidArgument);
  CHECK_THROWS_AS(pprl::normalize_per_cloud(make_cloud<3>({{0, 0, 0}, {kNaN, 0, 0}})), InvalidArgument);
  CHECK_THROWS_AS(pprl::normalize_per_cloud(make_cloud<3>({{0, 0, 0}, {0, kInf, 0}})), InvalidArgument);
  const auto cloud = make_cloud<3>({{1, 2, 3}});
  CHECK_THROWS_AS(pprl::denormalize(cloud, Normalization{{0, 0, 0}, 0.0}), InvalidArgument);
  CHECK_THROWS_AS(pprl::denormalize(cloud, Normalization{{0, 0, kNaN}, 1.0}), InvalidArgument);
}

// ------------------------------------------------------------------------------------------------ target points

TEST_CASE("append_target_points adds count coloured points inside the cube (Width 6)") {
  const auto cloud = make_cloud<6>({{1, 1, 1, 0, 0, 1}, {2, 2, 2, 0, 1, 0}});
  const Vec3d position{0.5, -0.2, 0.3};
  const double side = 0.14;  // +-0.07 m, as in the paper
  Rng rng(11);
  const auto out = pprl::append_target_points(cloud, position, side, 50, {1, 0, 0}, rng);
  REQUIRE(out.size() == 52);
  for (Index i = 0; i < 2; ++i)
    for (int c = 0; c < 6; ++c) CHECK(out(i, c) == cloud(i, c));  // input first, unchanged
  std::array<double, 3> lo{kInf, kInf, kInf}, hi{-kInf, -kInf, -kInf};
  for (Index i = 2; i < out.size(); ++i) {
    for (std::size_t c = 0; c < 3; ++c) {
      const double x = out(i, static_cast<int>(c));
      CHECK(x >= position[c] - side / 2 - 1e-6);
      CHECK(x <= position[c] + side / 2 + 1e-6);
      lo[c] = std::min(lo[c], x);
      hi[c] = std::max(hi[c], x);
    }
    CHECK(out(i, 3) == 1.0f);
    CHECK(out(i, 4) == 0.0f);
    CHECK(out(i, 5) == 0.0f);
  }
  for (std::size_t c = 0; c < 3; ++c) CHECK(hi[c] - lo[c] > 0.1);  // the points fill the cube, not one spot

  // The draw order is x, y, z per point from rng.uniform().
  Rng replay(11);
  for (Index i = 2; i < 4; ++i)
    for (std::size_t c = 0; c < 3; ++c)
      CHECK(out(i, static_cast<int>(c)) == static_cast<float>(position[c] + side * (replay.uniform() - 0.5)));
}

TEST_CASE("append_target_points is reproducible per seed (Width 3)") {
  const auto cloud = make_cloud<3>({{0, 0, 0}});
  Rng a(3), b(3), c(4);
  const auto out_a = pprl::append_target_points(cloud, {0, 0, 1}, 0.2, 20, a);
  const auto out_b = pprl::append_target_points(cloud, {0, 0, 1}, 0.2, 20, b);
  const auto out_c = pprl::append_target_points(cloud, {0, 0, 1}, 0.2, 20, {1, 0, 0}, c);
  REQUIRE(out_a.size() == 21);
  CHECK(out_a.values() == out_b.values());
  CHECK(out_a.values() != out_c.values());
  for (Index i = 1; i < out_a.size(); ++i) {
    CHECK(std::abs(out_a(i, 0)) <= 0.1f + 1e-6f);
    CHECK(std::abs(out_a(i, 1)) <= 0.1f + 1e-6f);
    CHECK(std::abs(out_a(i, 2) - 1.0f) <= 0.1f + 1e-6f);
  }
  // count 0 is a plain copy.
  Rng d(3);
  CHECK(pprl::append_target_points(cloud, {0, 0, 1}, 0.2, 0, d).values() == cloud.values());
}

TEST_CASE("append_target_points rejects bad arguments") {
  const auto rgb = make_cloud<6>({{0, 0, 0, 0, 0, 0}});
  const auto xyz = make_cloud<3>({{0, 0, 0}});
  Rng rng(1);
  CHECK_THROWS_AS(pprl::append_target_points(rgb, {0, 0, 0}, 0.0, 5, {1, 0, 0}, rng), InvalidArgument);
  CHECK_THROWS_AS(pprl::append_target_points(rgb, {0, 0, 0}, -0.1, 5, {1, 0, 0}, rng), InvalidArgument);
  CHECK_THROWS_AS(pprl::append_target_points(rgb, {0, 0, 0}, kNaN, 5, {1, 0, 0}, rng), InvalidArgument);
  CHECK_THROWS_AS(pprl::append_target_points(rgb, {0, 0, 0}, 0.1, -1, {1, 0, 0}, rng), InvalidArgument);
  CHECK_THROWS_AS(pprl::append_target_points(rgb, {0, kInf, 0}, 0.1, 5, {1, 0, 0}, rng), InvalidArgument);
  CHECK_THROWS_AS(pprl::append_target_points(rgb, {0, 0, 0}, 0.1, 5, {1.5, 0, 0}, rng), InvalidArgument);
  CHECK_THROWS_AS(pprl::append_target_points(rgb, {0, 0, 0}, 0.1, 5, {0, -0.1, 0}, rng), InvalidArgument);
  CHECK_THROWS_AS(pprl::append_target_points(rgb, {0, 0, 0}, 0.1, 5, {0, 0, kNaN}, rng), InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::append_target_points(rgb, {0, 0, 0}, 0.1, 5, {0, 0, 2}, rng),
                       doctest::Contains("append_target_points: colour b"), InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::append_target_points(xyz, {0, 0, 0}, 0.0, 5, rng),
                       doctest::Contains("append_target_points: side"), InvalidArgument);
  // For Width 3 the colour is ignored, so an out-of-range one is not an error.
  CHECK_NOTHROW(pprl::append_target_points(xyz, {0, 0, 0}, 0.1, 5, {2, 0, 0}, rng));
}

// ------------------------------------------------------------------------------------------------ rigid_transform

namespace {
// Rotation by +90 degrees about z, row-major: (x, y, z) -> (-y, x, z).
constexpr std::array<double, 9> rot_z90{0, -1, 0, 1, 0, 0, 0, 0, 1};
// (1,0,0) -> (0,1,0) + t; (0,2,0) -> (-2,0,0) + t; (1,2,3) -> (-2,1,3) + t, with t = (1, 2, 3).
const Vec3d t123{1, 2, 3};
}  // namespace

TEST_CASE("rigid_transform: 90 degrees about z plus a translation, all overloads") {
  const auto cloud = make_cloud<6>({{1, 0, 0, 1, 0, 0}, {0, 2, 0, 0, 1, 0}, {1, 2, 3, 0.25, 0.5, 0.75}});
  const std::initializer_list<std::array<double, 6>> expected = {
      {1, 3, 3, 1, 0, 0}, {-1, 2, 3, 0, 1, 0}, {-1, 3, 6, 0.25, 0.5, 0.75}};

  check_cloud(pprl::rigid_transform(cloud, rot_z90, t123), expected);

  const Eigen::Matrix3d r = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(rot_z90.data());
  check_cloud(pprl::rigid_transform(cloud, r, t123), expected);

  Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
  m.topLeftCorner<3, 3>() = r;
  m.topRightCorner<3, 1>() = Eigen::Vector3d(1, 2, 3);
  check_cloud(pprl::rigid_transform(cloud, m), expected);

  Eigen::Isometry3d iso = Eigen::Isometry3d::Identity();
  iso.rotate(Eigen::AngleAxisd(std::numbers::pi / 2, Eigen::Vector3d::UnitZ()));
  iso.pretranslate(Eigen::Vector3d(1, 2, 3));
  check_cloud(pprl::rigid_transform(cloud, iso), expected, 1e-6);

  // Width 3, and the inverse rotation (the transpose) undoes it.
  const auto xyz = make_cloud<3>({{1, 0, 0}, {0, 2, 0}});
  const auto moved = pprl::rigid_transform(xyz, rot_z90, {0, 0, 0});
  check_cloud(moved, {{0, 1, 0}, {-2, 0, 0}});
  check_cloud(pprl::rigid_transform(moved, Eigen::Matrix3d(r.transpose()), {0, 0, 0}), {{1, 0, 0}, {0, 2, 0}});
}

TEST_CASE("rigid_transform rejects non-rigid matrices and bad translations") {
  const auto cloud = make_cloud<3>({{1, 2, 3}});
  const Eigen::Matrix3d scale2 = 2.0 * Eigen::Matrix3d::Identity();
  const Eigen::Matrix3d reflect = Eigen::Vector3d(1, 1, -1).asDiagonal();
  Eigen::Matrix3d shear = Eigen::Matrix3d::Identity();
  shear(0, 1) = 0.1;
  CHECK_THROWS_AS(pprl::rigid_transform(cloud, scale2, {0, 0, 0}), InvalidArgument);
  CHECK_THROWS_AS(pprl::rigid_transform(cloud, reflect, {0, 0, 0}), InvalidArgument);
  CHECK_THROWS_AS(pprl::rigid_transform(cloud, shear, {0, 0, 0}), InvalidArgument);
  CHECK_THROWS_AS(pprl::rigid_transform(cloud, Eigen::Matrix3d::Constant(kNaN), {0, 0, 0}), InvalidArgument);
  CHECK_THROWS_AS(pprl::rigid_transform(cloud, rot_z90, {0, kNaN, 0}), InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::rigid_transform(cloud, rot_z90, {0, 0, kInf}),
                       doctest::Contains("rigid_transform: translation[2]"), InvalidArgument);
  CHECK_THROWS_WITH_AS(pprl::rigid_transform(cloud, reflect, {0, 0, 0}), doctest::Contains("determinant"),
                       InvalidArgument);

  Eigen::Matrix4d bad_row = Eigen::Matrix4d::Identity();
  bad_row(3, 2) = 1.0;
  CHECK_THROWS_WITH_AS(pprl::rigid_transform(cloud, bad_row),
                       doctest::Contains("rigid_transform: matrix is not a rigid transform: last row"), InvalidArgument);
  Eigen::Matrix4d scaled = Eigen::Matrix4d::Identity();
  scaled.topLeftCorner<3, 3>() = scale2;
  CHECK_THROWS_WITH_AS(pprl::rigid_transform(cloud, scaled),
                       doctest::Contains("rigid_transform: matrix is not a rigid transform: rotation part"),
                       InvalidArgument);
  Eigen::Matrix4d reflected = Eigen::Matrix4d::Identity();
  reflected.topLeftCorner<3, 3>() = reflect;
  CHECK_THROWS_AS(pprl::rigid_transform(cloud, reflected), InvalidArgument);
  Eigen::Matrix4d nan_t = Eigen::Matrix4d::Identity();
  nan_t(1, 3) = kNaN;
  CHECK_THROWS_AS(pprl::rigid_transform(cloud, nan_t), InvalidArgument);
  Eigen::Isometry3d not_iso;
  not_iso.matrix() = scaled;
  CHECK_THROWS_AS(pprl::rigid_transform(cloud, not_iso), InvalidArgument);
  // Within tolerance is accepted.
  Eigen::Matrix4d almost = Eigen::Matrix4d::Identity();
  almost(0, 0) = 1.0 + 1e-9;
  CHECK_NOTHROW(pprl::rigid_transform(cloud, almost));
}
