#include <doctest/doctest.h>

#include <set>

#include "cloud_gen.hpp"
#include "pprl/kernels/fps.hpp"
#include "pprl/kernels/reference.hpp"

using namespace pprl;
using pprl::test::Shape;

TEST_CASE_TEMPLATE("SIMD FPS gives the reference's indices on many clouds", T, float, double) {
  const Index sizes[] = {1, 2, 15, 31, 32, 33, 800, 2000, 10000};
  std::uint64_t seed = 1;
  for (Index n : sizes) {
    for (Shape shape : pprl::test::all_shapes) {
      const auto cloud = pprl::test::make_cloud<3, T>(n, shape, seed++);
      for (Index m : {Index(1), std::min<Index>(n, 50), std::min<Index>(n, 64), n}) {
        if (n == 10000 && m == n) continue;  // quadratic reference: keep it quick
        const Index start = static_cast<Index>((seed * 7) % static_cast<std::uint64_t>(n));
        CAPTURE(n);
        CAPTURE(m);
        CAPTURE(pprl::test::shape_name(shape));
        const auto fast = kernels::farthest_point_sample<T>(cloud.view(), m, start);
        const auto ref = kernels::reference::farthest_point_sample<T>(cloud.view(), m, start);
        REQUIRE(fast == ref);
        CHECK(fast[0] == start);
      }
    }
  }
}

TEST_CASE("FPS picks distinct points while distinct points remain, and hand-checked order") {
  // Points on a line at 0, 1, 3, 10: from 0 the farthest is 10, then 3 is farther from {0, 10} than 1.
  std::vector<float> v{0, 0, 0, 1, 0, 0, 3, 0, 0, 10, 0, 0};
  PointCloud<3> cloud(v);
  CHECK(kernels::farthest_point_sample(cloud.view(), 4) == std::vector<Index>{0, 3, 2, 1});
  CHECK(kernels::farthest_point_sample(cloud.view(), 3, 3) == std::vector<Index>{3, 0, 2});
  const auto c = pprl::test::make_cloud<3>(500, Shape::uniform, 3);
  const auto idx = kernels::farthest_point_sample(c.view(), 200);
  CHECK(std::set<Index>(idx.begin(), idx.end()).size() == 200);
}

TEST_CASE("FPS ties go to the lowest index; all-equal clouds repeat index 0 after the start") {
  std::vector<float> v(3 * 5, 1.0f);
  PointCloud<3> cloud(v);
  CHECK(kernels::farthest_point_sample(cloud.view(), 3, 2) == std::vector<Index>{2, 0, 0});
  // Square corners: from corner 0, corners 1 and 2 tie at distance 1 on the axes, 3 is farthest (diagonal).
  std::vector<float> sq{0, 0, 0, 1, 0, 0, 0, 1, 0, 1, 1, 0};
  CHECK(kernels::farthest_point_sample(PointCloud<3>(sq).view(), 3) == std::vector<Index>{0, 3, 1});
}

TEST_CASE("FPS reads xyz of an xyz+rgb cloud and ignores the colours") {
  const auto c6 = pprl::test::make_cloud<6>(700, Shape::uniform, 11);
  std::vector<float> xyz;
  for (Index i = 0; i < c6.size(); ++i)
    for (int c = 0; c < 3; ++c) xyz.push_back(c6(i, c));
  PointCloud<3> c3(xyz);
  CHECK(kernels::farthest_point_sample(c6.view(), 44) == kernels::farthest_point_sample(c3.view(), 44));
}

TEST_CASE("fps_count_for_ratio follows the reference's float32 ceil") {
  CHECK(kernels::fps_count_for_ratio(800, 1.0 / 16) == 50);
  CHECK(kernels::fps_count_for_ratio(801, 1.0 / 16) == 51);
  CHECK(kernels::fps_count_for_ratio(1, 1.0 / 16) == 1);
  CHECK(kernels::fps_count_for_ratio(2000, 1.0 / 16) == 125);
  CHECK_THROWS_AS(kernels::fps_count_for_ratio(10, 0.0), InvalidArgument);
  CHECK_THROWS_AS(kernels::fps_count_for_ratio(10, 1.5), InvalidArgument);
}

TEST_CASE("fps_batch: ragged clouds, global indices, ratio or fixed count, seeded random start") {
  CloudBatch<6> batch;
  const Index sizes[] = {800, 33, 2000, 1, 160};
  std::vector<PointCloud<6>> clouds;
  for (Index i = 0; i < 5; ++i) clouds.push_back(pprl::test::make_cloud<6>(sizes[i], Shape::uniform, 100 + i));
  for (auto& c : clouds) batch.push_back(c.view());

  kernels::FpsOptions opt;  // ratio 1/16, start 0
  const auto r = kernels::fps_batch(batch.view(), opt, nullptr, 2);
  REQUIRE(r.size() == 5);
  const Index expect_counts[] = {50, 3, 125, 1, 10};
  for (Index b = 0; b < 5; ++b) {
    CHECK(r.count(b) == expect_counts[b]);
    const auto ref = kernels::reference::farthest_point_sample(clouds[b].view(), r.count(b), 0);
    for (Index s = 0; s < r.count(b); ++s) CHECK(r.values[r.offsets[b] + s] == ref[s] + batch.offsets()[b]);
  }

  opt.random_start = true;
  Rng rng1(5), rng2(5), rng3(6);
  const auto a = kernels::fps_batch(batch.view(), opt, &rng1, 2);
  const auto b1 = kernels::fps_batch(batch.view(), opt, &rng2, 1);
  const auto c = kernels::fps_batch(batch.view(), opt, &rng3, 2);
  CHECK(a.values == b1.values);  // same seed, any thread count
  CHECK(a.values != c.values);
  CHECK_THROWS_AS(kernels::fps_batch(batch.view(), opt, nullptr), InvalidArgument);

  kernels::FpsOptions fixed;
  fixed.count = 2;
  CHECK_THROWS_WITH(kernels::fps_batch(batch.view(), fixed), doctest::Contains("cloud 3 has 1 points"));
}

TEST_CASE("FPS rejects bad arguments") {
  const auto c = pprl::test::make_cloud<3>(10, Shape::uniform, 1);
  CHECK_THROWS_AS(kernels::farthest_point_sample(c.view(), 11), InvalidArgument);
  CHECK_THROWS_AS(kernels::farthest_point_sample(c.view(), 0), InvalidArgument);
  CHECK_THROWS_AS(kernels::farthest_point_sample(c.view(), 3, 10), InvalidArgument);
}
