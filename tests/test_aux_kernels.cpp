// Kernels of the PPRL+Aux reconstruction: Morton codes exactly as the reference quantises them, and the Chamfer
// nearest-neighbour kernel against its plain reference.
#include <doctest/doctest.h>

#include <algorithm>

#include "cloud_gen.hpp"
#include "pprl/core/random.hpp"
#include "pprl/kernels/chamfer.hpp"
#include "pprl/kernels/morton.hpp"
#include "pprl/kernels/reference.hpp"

using namespace pprl;

TEST_CASE("Morton quantisation and bit interleaving follow the reference") {
  using kernels::morton_code;
  using kernels::morton_quantise;
  CHECK(morton_quantise(-1.0f) == 0);
  CHECK(morton_quantise(0.0f) == (1u << 20));
  CHECK(morton_quantise(-1.0f + 0x1p-20f) == 1);
  // round half to even: 2^20 (p + 1) = 0.5 -> 0, 1.5 -> 2, 2.5 -> 2
  CHECK(morton_quantise(-1.0f + 0x1p-21f) == 0);
  CHECK(morton_quantise(-1.0f + 3 * 0x1p-21f) == 2);
  CHECK(morton_quantise(-1.0f + 5 * 0x1p-21f) == 2);
  // out of [-1, 1): 21-bit wrap of the two's complement value
  CHECK(morton_quantise(1.0f) == ((2u << 20) & 0x1FFFFFu));
  CHECK(morton_quantise(-1.5f) == ((std::uint64_t(1) << 21) - (std::uint64_t(1) << 19)));  // -2^19 mod 2^21
  CHECK(kernels::morton_spread(0b111) == 0b1001001);
  CHECK(morton_code(-1.0f + 0x1p-20f, -1.0f, -1.0f) == 1);  // x is the least significant bit of a triple
  CHECK(morton_code(-1.0f, -1.0f + 0x1p-20f, -1.0f) == 2);
  CHECK(morton_code(-1.0f, -1.0f, -1.0f + 0x1p-20f) == 4);
  CHECK(morton_code(0.0f, 0.0f, 0.0f) == (7ull << 60));
  CHECK(morton_code(-1.0f, -1.0f, -1.0f) == 0);  // padding centres (-1) sort last
}

TEST_CASE("Morton order is descending by code, lower index first on ties, padding last") {
  const std::vector<float> c{0.5f, 0.5f, 0.5f,  -1.f, -1.f, -1.f,  -0.5f, -0.5f, -0.5f,
                             0.5f, 0.5f, 0.5f,  0.9f, -0.9f, 0.1f};
  const auto order = kernels::morton_order(c.data(), 5);
  CHECK(order.front() == 0);
  CHECK(order[1] == 3);  // the duplicate of centre 0, after it
  CHECK(order.back() == 1);
  std::vector<std::uint64_t> codes;
  for (Index i : order) codes.push_back(kernels::morton_code(c[i * 3], c[i * 3 + 1], c[i * 3 + 2]));
  CHECK(std::is_sorted(codes.rbegin(), codes.rend()));
}

TEST_CASE("Morton order into kept vectors equals a stable sort by descending code, across sizes and ties") {
  // coordinates on a coarse lattice (many equal codes) with padding centres mixed in; the same scratch vectors
  // serve every size, growing and shrinking
  std::vector<std::pair<std::uint64_t, Index>> keys;
  std::vector<Index> order;
  Rng rng(7);
  for (Index n : {0, 1, 2, 50, 17, 300, 64}) {
    std::vector<float> c(static_cast<std::size_t>(3 * n));
    for (auto& v : c) v = rng.uniform() < 0.1 ? -1.0f : static_cast<float>(static_cast<int>(rng.uniform() * 4)) * 0.25f;
    kernels::morton_order(c.data(), n, keys, order);
    std::vector<Index> expected(static_cast<std::size_t>(n));
    for (Index i = 0; i < n; ++i) expected[i] = i;
    auto code = [&](Index i) { return kernels::morton_code(c[3 * i], c[3 * i + 1], c[3 * i + 2]); };
    std::stable_sort(expected.begin(), expected.end(), [&](Index a, Index b) { return code(a) > code(b); });
    CAPTURE(n);
    CHECK(order == expected);
    CHECK(kernels::morton_order(c.data(), n) == expected);
  }
}

TEST_CASE_TEMPLATE("Chamfer nearest neighbours match the plain scan, with ties to the lowest index", T, float, double) {
  std::uint64_t seed = 1;
  for (Index na : {1, 5, 32, 33}) {
    for (Index nb : {1, 16, 31, 32, 100}) {
      for (auto shape : {pprl::test::Shape::uniform, pprl::test::Shape::lattice, pprl::test::Shape::duplicates}) {
        const auto a = pprl::test::make_cloud<6, T>(na, shape, seed++);
        const auto b = pprl::test::make_cloud<6, T>(nb, shape, seed++);
        std::vector<T> d(static_cast<std::size_t>(na)), rd(static_cast<std::size_t>(na));
        std::vector<Index> i(static_cast<std::size_t>(na)), ri(static_cast<std::size_t>(na));
        kernels::nearest_neighbours<T>(a.data(), na, 6, b.data(), nb, 6, d.data(), i.data());
        kernels::reference::nearest_neighbours<T>(a.data(), na, 6, b.data(), nb, 6, rd.data(), ri.data());
        CAPTURE(na);
        CAPTURE(nb);
        REQUIRE(d == rd);
        REQUIRE(i == ri);
        // the caller-scratch overload (what the loss uses): the same results, scratch left with garbage first
        kernels::AlignedVector<T> scratch(static_cast<std::size_t>(kernels::nearest_scratch_size<T>(nb)), T(-7));
        std::vector<T> d2(static_cast<std::size_t>(na));
        std::vector<Index> i2(static_cast<std::size_t>(na));
        kernels::nearest_neighbours<T>(a.data(), na, 6, b.data(), nb, 6, d2.data(), i2.data(), scratch.data());
        REQUIRE(d2 == rd);
        REQUIRE(i2 == ri);
      }
    }
  }
}

TEST_CASE("Chamfer nearest neighbours refuse a misaligned scratch buffer") {
  const std::vector<float> a{0, 0, 0}, b{0, 0, 1};
  kernels::AlignedVector<float> scratch(static_cast<std::size_t>(kernels::nearest_scratch_size<float>(1) + 1));
  float d[1];
  Index i[1];
  CHECK_THROWS_AS(kernels::nearest_neighbours<float>(a.data(), 1, 3, b.data(), 1, 3, d, i, scratch.data() + 1),
                  InvalidArgument);
}

TEST_CASE("Chamfer distance of hand-made sets") {
  // a = {(0,0,0), (2,0,0)}, b = {(0,0,1)}: a->b distances 1 and 5, b->a distance 1 -> (1+5)/2 + 1 = 4.
  const std::vector<float> a{0, 0, 0, 2, 0, 0}, b{0, 0, 1};
  float dab[2], dba[1];
  Index iab[2], iba[1];
  CHECK(kernels::chamfer(a.data(), 2, 3, b.data(), 1, 3, dab, iab, dba, iba) == doctest::Approx(4.0));
  CHECK(iba[0] == 0);
  CHECK(iab[1] == 0);
  CHECK_THROWS_AS(kernels::chamfer(a.data(), 2, 3, b.data(), 0, 3, dab, iab, dba, iba), InvalidArgument);
}
