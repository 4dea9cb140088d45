#include <doctest/doctest.h>

#include "cloud_gen.hpp"
#include "pprl/kernels/knn.hpp"
#include "pprl/kernels/reference.hpp"

using namespace pprl;
using pprl::test::Shape;

template <int K, class T>
void check_all_queries(const PointCloud<3, T>& cloud, kernels::ShortCloud policy, Index max_queries) {
  kernels::SoaXyz<T, kernels::DefaultArch> soa;
  soa.assign(cloud.view());
  kernels::KnnScratch<T> scratch;
  std::vector<Index> out(K);
  std::vector<T> d(K);
  const Index step = std::max<Index>(1, cloud.size() / max_queries);
  for (Index q = 0; q < cloud.size(); q += step) {
    CAPTURE(q);
    // the dispatching entry (the AVX-512 path for float where compiled), then the generic path
    kernels::knn_query<K>(soa, cloud(q, 0), cloud(q, 1), cloud(q, 2), out.data(), d.data(), scratch, policy);
    std::vector<T> ref_d;
    const auto ref = kernels::reference::knn<K, T>(cloud.view(), q, policy, &ref_d);
    REQUIRE(out == ref);
    REQUIRE(d == ref_d);
    kernels::knn_query_generic<K>(soa, cloud(q, 0), cloud(q, 1), cloud(q, 2), out.data(), d.data(), scratch, policy);
    REQUIRE(out == ref);
    REQUIRE(d == ref_d);
  }
}

TEST_CASE_TEMPLATE("SIMD kNN gives the reference's sorted indices on many clouds", T, float, double) {
  const Index sizes[] = {32, 33, 64, 100, 800, 2000, 10000};
  std::uint64_t seed = 17;
  for (Index n : sizes) {
    for (Shape shape : pprl::test::all_shapes) {
      CAPTURE(n);
      CAPTURE(pprl::test::shape_name(shape));
      const auto cloud = pprl::test::make_cloud<3, T>(n, shape, seed++);
      check_all_queries<32, T>(cloud, kernels::ShortCloud::error, 64);
      check_all_queries<8, T>(cloud, kernels::ShortCloud::error, 16);
    }
  }
}

TEST_CASE("kNN includes the query point first and orders ties by index") {
  // Lattice 0..3 on a line, query at point 1 (x = 1): distances 1, 0, 1, 4 -> order 1, 0, 2, 3.
  std::vector<float> v{0, 0, 0, 1, 0, 0, 2, 0, 0, 3, 0, 0};
  PointCloud<3> cloud(v);
  kernels::SoaXyz<float, kernels::DefaultArch> soa;
  soa.assign(cloud.view());
  kernels::KnnScratch<float> scratch;
  Index out[4];
  float d[4];
  kernels::knn_query<4>(soa, 1.0f, 0.0f, 0.0f, out, d, scratch);
  CHECK(std::vector<Index>(out, out + 4) == std::vector<Index>{1, 0, 2, 3});
  CHECK(std::vector<float>(d, d + 4) == std::vector<float>{0, 1, 1, 4});
}

TEST_CASE("clouds with fewer than k points: an error by default, or repeat the nearest") {
  for (Index n : {Index(1), Index(5), Index(31)}) {
    CAPTURE(n);
    for (Shape shape : pprl::test::all_shapes) {
      const auto cloud = pprl::test::make_cloud<3>(n, shape, 40 + n);
      CHECK_THROWS_WITH_AS((check_all_queries<32, float>(cloud, kernels::ShortCloud::error, 8)),
                           doctest::Contains("fewer than k = 32"), InvalidArgument);
      check_all_queries<32, float>(cloud, kernels::ShortCloud::repeat_nearest, 8);
    }
  }
  // The repeated list cycles from the nearest: 3 points, k = 7.
  std::vector<float> v{0, 0, 0, 5, 0, 0, 1, 0, 0};
  kernels::SoaXyz<float, kernels::DefaultArch> soa;
  soa.assign(PointCloud<3>(v).view());
  kernels::KnnScratch<float> scratch;
  Index out[7];
  kernels::knn_query<7>(soa, 0.f, 0.f, 0.f, out, static_cast<float*>(nullptr), scratch, kernels::ShortCloud::repeat_nearest);
  CHECK(std::vector<Index>(out, out + 7) == std::vector<Index>{0, 2, 1, 0, 2, 1, 0});
}

TEST_CASE("knn_batch over FPS centres of a ragged xyz+rgb batch") {
  CloudBatch<6> batch;
  std::vector<PointCloud<6>> clouds;
  const Index sizes[] = {800, 40, 2000, 512};
  for (Index i = 0; i < 4; ++i) clouds.push_back(pprl::test::make_cloud<6>(sizes[i], Shape::duplicates, 7 + i));
  for (auto& c : clouds) batch.push_back(c.view());
  const auto centres = kernels::fps_batch(batch.view(), kernels::FpsOptions{});
  std::vector<float> dist;
  const auto nb = kernels::knn_batch<32>(batch.view(), centres, kernels::ShortCloud::error, &dist, 2);
  REQUIRE(nb.size() == centres.values.size() * 32);
  for (Index b = 0; b < 4; ++b) {
    const Index base = batch.offsets()[b];
    for (Index c = centres.offsets[b]; c < centres.offsets[b + 1]; ++c) {
      std::vector<float> ref_d;
      const auto ref = kernels::reference::knn<32>(clouds[b].view(), centres.values[c] - base,
                                                   kernels::ShortCloud::error, &ref_d);
      for (Index s = 0; s < 32; ++s) {
        REQUIRE(nb[c * 32 + s] == ref[s] + base);
        REQUIRE(dist[c * 32 + s] == ref_d[s]);
      }
    }
  }
  CloudBatch<6> small;
  small.push_back(clouds[0].view());
  small.push_back(pprl::test::make_cloud<6>(20, Shape::uniform, 1).view());
  const auto sc = kernels::fps_batch(small.view(), kernels::FpsOptions{});
  CHECK_THROWS_WITH(kernels::knn_batch<32>(small.view(), sc), doctest::Contains("cloud 1 has 20 points"));
  CHECK_NOTHROW(kernels::knn_batch<32>(small.view(), sc, kernels::ShortCloud::repeat_nearest));
  auto bad = centres;
  bad.values[0] = batch.offsets()[1];  // a point of cloud 1 listed as a centre of cloud 0
  CHECK_THROWS_WITH(kernels::knn_batch<32>(batch.view(), bad), doctest::Contains("is not a point of that cloud"));
}
