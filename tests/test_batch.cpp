#include <doctest/doctest.h>

#include <cmath>
#include <limits>
#include <vector>

#include "pprl/cloud/batch.hpp"

using pprl::CloudBatch;
using pprl::Index;

TEST_CASE("CloudBatch stores ragged clouds as CSR") {
  CloudBatch<3> batch;
  const std::vector<float> a{0, 0, 0, 1, 1, 1};
  const std::vector<float> b{2, 2, 2};
  batch.push_back({a.data(), 2});
  batch.push_back({b.data(), 1});
  CHECK(batch.size() == 2);
  CHECK(batch.total_points() == 3);
  CHECK(batch.cloud_size(0) == 2);
  CHECK(batch.cloud_size(1) == 1);
  CHECK(batch.cloud(1)(0, 2) == 2.0f);
  CHECK(batch.offsets() == std::vector<Index>{0, 2, 3});
  CHECK_NOTHROW(batch.validate());
  CHECK(batch.view().max_cloud_size() == 2);
}

TEST_CASE("CloudBatch construction checks sizes and structure") {
  CHECK_THROWS_AS(CloudBatch<3>(std::vector<float>(7), {0, 2}), pprl::ShapeError);
  CHECK_THROWS_AS(CloudBatch<3>(std::vector<float>(9), {0, 2}), pprl::ShapeError);
  CHECK_THROWS_WITH(CloudBatch<3>(std::vector<float>(9), {0, 2, 1, 3}),
                    doctest::Contains("offsets not monotone at cloud 1"));
  CHECK_THROWS_WITH(CloudBatch<3>(std::vector<float>(9), {0, 3, 3}), doctest::Contains("cloud 1 has zero points"));
  CHECK_THROWS_WITH(CloudBatch<3>(std::vector<float>(9), {1, 3}), doctest::Contains("offsets[0] must be 0"));
  CHECK_NOTHROW(CloudBatch<3>(std::vector<float>(9), {0, 1, 3}));
  // found by tests/fuzz/fuzz_cloud_batch: offsets so large that offsets.back() * Width overflowed (undefined
  // behaviour, reported by UBSan in the sanitizer build); now compared in points
  CHECK_THROWS_WITH_AS(CloudBatch<6>(std::vector<float>(6), {0, std::int64_t(1) << 62}),
                       doctest::Contains("offsets end at 4611686018427387904 points but the buffer holds 1"),
                       pprl::ShapeError);
  CHECK_THROWS_AS(CloudBatch<3>(std::vector<float>(3), {0, 1, std::numeric_limits<std::int64_t>::max()}),
                  pprl::ShapeError);
}

TEST_CASE("validate names the cloud, the point and the problem") {
  std::vector<float> v(6 * 5, 0.5f);
  SUBCASE("NaN") {
    v[6 * 3 + 1] = std::numeric_limits<float>::quiet_NaN();
    CloudBatch<6> batch(v, {0, 2, 5});
    CHECK_THROWS_WITH_AS(batch.validate(), "cloud 1: point 1 has a NaN coordinate (y)", pprl::InvalidArgument);
  }
  SUBCASE("infinity") {
    v[6 * 0 + 2] = -std::numeric_limits<float>::infinity();
    CloudBatch<6> batch(v, {0, 2, 5});
    CHECK_THROWS_WITH(batch.validate(), "cloud 0: point 0 has a infinite coordinate (z)");
  }
  SUBCASE("colour out of range") {
    v[6 * 4 + 5] = 1.5f;
    CloudBatch<6> batch(v, {0, 2, 5});
    CHECK_THROWS_WITH(batch.validate(), doctest::Contains("cloud 1: point 2 has colour b = 1.5 outside [0, 1]"));
  }
  SUBCASE("negative colour") {
    v[6 * 1 + 3] = -0.01f;
    CloudBatch<6> batch(v, {0, 2, 5});
    CHECK_THROWS_WITH(batch.validate(), doctest::Contains("cloud 0: point 1 has colour r"));
  }
  SUBCASE("colours are not checked for xyz clouds") {
    std::vector<float> w(9, 7.0f);
    CloudBatch<3> batch(w, {0, 3});
    CHECK_NOTHROW(batch.validate());
  }
  SUBCASE("valid") {
    CloudBatch<6> batch(v, {0, 2, 5});
    CHECK_NOTHROW(batch.validate());
  }
}

TEST_CASE("a view over user buffers validates without copying") {
  std::vector<float> v{0, 0, 0, 1, 2, 3};
  std::vector<Index> off{0, 2, 2};
  pprl::CloudBatchView<3> view{v.data(), off};
  CHECK_THROWS_WITH(pprl::validate(view), doctest::Contains("cloud 1 has zero points"));
  CHECK_NOTHROW(pprl::validate(view, /*allow_empty=*/true));
}
