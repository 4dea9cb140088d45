#include <doctest/doctest.h>

#include <algorithm>
#include <atomic>
#include <limits>
#include <numeric>
#include <set>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

#include "pprl/core/error.hpp"
#include "pprl/core/parallel.hpp"
#include "pprl/core/random.hpp"

TEST_CASE("Rng is reproducible per seed and differs between seeds") {
  pprl::Rng a(42), b(42), c(43);
  for (int i = 0; i < 100; ++i) {
    const auto x = a();
    CHECK(x == b());
    (void)c();
  }
  pprl::Rng d(42), e(43);
  int same = 0;
  for (int i = 0; i < 100; ++i) same += d() == e();
  CHECK(same == 0);
}

TEST_CASE("Rng uniform, below and normal have the right ranges and moments") {
  pprl::Rng rng(7);
  double sum = 0, sum2 = 0;
  const int n = 200000;
  std::vector<int> counts(10, 0);
  for (int i = 0; i < n; ++i) {
    const double u = rng.uniform();
    REQUIRE(u >= 0.0);
    REQUIRE(u < 1.0);
    const auto k = rng.below(10);
    REQUIRE(k < 10);
    counts[k]++;
    const double z = rng.normal();
    sum += z;
    sum2 += z * z;
  }
  CHECK(sum / n == doctest::Approx(0.0).epsilon(0.01).scale(1.0));
  CHECK(sum2 / n == doctest::Approx(1.0).epsilon(0.01));
  for (int c : counts) CHECK(c == doctest::Approx(n / 10).epsilon(0.03));
}

TEST_CASE("Rng shuffle is a permutation") {
  pprl::Rng rng(1);
  std::vector<int> v(100);
  std::iota(v.begin(), v.end(), 0);
  rng.shuffle(v.begin(), v.end());
  CHECK(!std::is_sorted(v.begin(), v.end()));
  std::sort(v.begin(), v.end());
  for (int i = 0; i < 100; ++i) CHECK(v[i] == i);
}

TEST_CASE("Rng::State: a saved state continues the stream, through its packed numbers too; bad states are refused") {
  pprl::Rng a(5);
  (void)a.normal();  // a cached normal draw is part of the state
  const pprl::Rng::State st = a.state();
  CHECK(st.has_spare);
  pprl::Rng b(99), c(98);
  b.set_state(st);
  c.set_state(pprl::Rng::State::unpack(st.pack()));
  CHECK(c.state() == st);
  for (int i = 0; i < 5; ++i) {
    const double x = a.normal();
    CHECK(b.normal() == x);
    CHECK(c.normal() == x);
  }
  auto packed = st.pack();
  packed[5] = 2;  // the flag
  CHECK_THROWS_WITH_AS(b.set_state(pprl::Rng::State::unpack(packed)), doctest::Contains("flag"), pprl::InvalidArgument);
  CHECK_FALSE(pprl::Rng::State::unpack(packed) == st);  // a bad flag is not the good state it packs like
  CHECK(pprl::Rng::State::unpack(st.pack()) == st);
  pprl::Rng::State zero = st;
  zero.words = {0, 0, 0, 0};
  CHECK_FALSE(zero.valid());
  CHECK_THROWS_WITH_AS(b.set_state(zero), doctest::Contains("all zero"), pprl::InvalidArgument);
  pprl::Rng::State nan = st;
  nan.spare = std::numeric_limits<double>::quiet_NaN();
  CHECK_THROWS_WITH_AS(b.set_state(nan), doctest::Contains("not finite"), pprl::InvalidArgument);
  CHECK(b.state() == c.state());  // refused states change nothing
}

TEST_CASE("require throws the named type with the streamed message") {
  CHECK_THROWS_WITH_AS(pprl::require(false, "point ", 17, " of cloud ", 3), "point 17 of cloud 3",
                       pprl::InvalidArgument);
  CHECK_NOTHROW(pprl::require(true, "never"));
  try {
    pprl::require<pprl::ShapeError>(false, "x");
    FAIL("no throw");
  } catch (const pprl::Error&) {
    CHECK(true);
  }
}

namespace {
// Throws E("msg") and reports which handlers caught it and what what() said there.
template <class E>
void check_error_type(const char* msg) {
  try {
    throw E(msg);
  } catch (const pprl::Error& e) {
    CHECK(std::string(e.what()) == msg);
  }
  try {
    throw E(msg);
  } catch (const std::exception& e) {  // exactly one std::exception base: this handler matches
    CHECK(std::string(e.what()) == msg);
  }
  if constexpr (std::is_base_of_v<pprl::InvalidArgument, E>) {
    try {
      throw E(msg);
    } catch (const std::invalid_argument& e) {
      CHECK(std::string(e.what()) == msg);
    }
    try {
      throw E(msg);
    } catch (const std::logic_error& e) {
      CHECK(std::string(e.what()) == msg);
    }
  } else {
    try {
      throw E(msg);
    } catch (const std::runtime_error& e) {
      CHECK(std::string(e.what()) == msg);
    }
  }
  // A handler for the standard base placed after pprl::Error's still sees the same object.
  bool caught_as_error = false;
  try {
    throw E(msg);
  } catch (const pprl::Error& e) {
    caught_as_error = true;
    CHECK(dynamic_cast<const std::exception*>(&e) != nullptr);
    CHECK(std::string(dynamic_cast<const std::exception&>(e).what()) == e.what());
  } catch (const std::exception&) {
  }
  CHECK(caught_as_error);
}
}  // namespace

TEST_CASE("every pprl error is caught as pprl::Error with its message, and as its standard bases") {
  static_assert(std::is_abstract_v<pprl::Error>);
  static_assert(std::is_base_of_v<std::invalid_argument, pprl::InvalidArgument>);
  static_assert(std::is_base_of_v<std::invalid_argument, pprl::ShapeError>);
  static_assert(std::is_base_of_v<std::runtime_error, pprl::IoError>);
  static_assert(std::is_convertible_v<pprl::InvalidArgument*, std::exception*>);  // unambiguous base
  static_assert(std::is_convertible_v<pprl::IoError*, std::exception*>);
  check_error_type<pprl::InvalidArgument>("bad argument 1");
  check_error_type<pprl::ShapeError>("bad shape [2, 3]");
  check_error_type<pprl::IoError>("file.safetensors: truncated");
  // the message built by require reaches a pprl::Error handler
  try {
    pprl::require<pprl::IoError>(false, "tensor '", "w", "' at byte ", 12);
    FAIL("no throw");
  } catch (const pprl::Error& e) {
    CHECK(std::string(e.what()) == "tensor 'w' at byte 12");
  }
}

TEST_CASE("parallel_chunks covers the range once, cuts at multiples of the granule, and stays serial when small") {
  for (const std::int64_t n : {std::int64_t(0), std::int64_t(1), std::int64_t(100), std::int64_t(1000),
                               std::int64_t(100003)}) {
    CAPTURE(n);
    std::vector<std::atomic<int>> hits(static_cast<std::size_t>(n));
    std::atomic<int> chunks{0}, misaligned{0};
    pprl::parallel_chunks(n, 300, 16, [&](std::int64_t b, std::int64_t e) {
      chunks++;
      if (b % 16 != 0) misaligned++;
      for (std::int64_t i = b; i < e; ++i) hits[static_cast<std::size_t>(i)]++;
    });
    for (auto& h : hits) CHECK(h.load() == 1);
    CHECK(misaligned.load() == 0);
    if (n < 600) CHECK(chunks.load() == (n > 0 ? 1 : 0));  // below 2 x min_per_thread: one call, f(0, n)
    CHECK(chunks.load() <= std::max(1, pprl::default_threads()));
  }
}

TEST_CASE("parallel_for visits every index once and rethrows the first error") {
  std::vector<std::atomic<int>> hits(1000);
  pprl::parallel_for(1000, 2, [&](std::int64_t i) { hits[i]++; });
  for (auto& h : hits) CHECK(h.load() == 1);
  CHECK_THROWS_AS(pprl::parallel_for(100, 2,
                                     [](std::int64_t i) {
                                       if (i == 37) throw pprl::InvalidArgument("bad 37");
                                     }),
                  pprl::InvalidArgument);
}
