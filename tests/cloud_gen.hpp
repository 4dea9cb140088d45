#pragma once
// Test clouds: random, with duplicates, collinear, all-equal, on a lattice (many exact distance ties).
#include <initializer_list>
#include <vector>

#include "pprl/cloud/batch.hpp"
#include "pprl/core/random.hpp"

namespace pprl::test {

enum class Shape { uniform, duplicates, collinear, all_equal, lattice };

inline const char* shape_name(Shape s) {
  switch (s) {
    case Shape::uniform: return "uniform";
    case Shape::duplicates: return "duplicates";
    case Shape::collinear: return "collinear";
    case Shape::all_equal: return "all_equal";
    case Shape::lattice: return "lattice";
  }
  return "?";
}

/// A cloud of n points of the given width and shape (colours uniform in [0, 1]).
template <int Width, class T = float>
PointCloud<Width, T> make_cloud(Index n, Shape shape, std::uint64_t seed) {
  Rng rng(seed);
  std::vector<T> v(static_cast<std::size_t>(n * Width));
  for (Index i = 0; i < n; ++i) {
    T* p = v.data() + i * Width;
    switch (shape) {
      case Shape::uniform:
        for (int c = 0; c < 3; ++c) p[c] = static_cast<T>(rng.uniform(-1.0, 1.0));
        break;
      case Shape::duplicates:  // every point repeated about 3 times, in shuffled positions
        for (int c = 0; c < 3; ++c) p[c] = static_cast<T>(rng.uniform(-1.0, 1.0));
        if (i > 0 && rng.uniform() < 0.66) {
          const Index src = static_cast<Index>(rng.below(static_cast<std::uint64_t>(i)));
          for (int c = 0; c < 3; ++c) p[c] = v[src * Width + c];
        }
        break;
      case Shape::collinear: {
        const T t = static_cast<T>(rng.uniform(-1.0, 1.0));
        p[0] = t;
        p[1] = 2 * t;
        p[2] = -t;
        break;
      }
      case Shape::all_equal:
        p[0] = T(0.25);
        p[1] = T(-0.5);
        p[2] = T(0.125);
        break;
      case Shape::lattice:  // integer lattice in a shuffled order: exact ties everywhere
        p[0] = static_cast<T>(rng.below(6));
        p[1] = static_cast<T>(rng.below(6));
        p[2] = static_cast<T>(rng.below(6));
        break;
    }
    for (int c = 3; c < Width; ++c) p[c] = static_cast<T>(rng.uniform());
  }
  return PointCloud<Width, T>(std::move(v));
}

/// A batch of uniform clouds of the given sizes, cloud i drawn with seed + i.
template <int Width>
CloudBatch<Width> make_uniform_batch(std::initializer_list<Index> sizes, std::uint64_t seed) {
  CloudBatch<Width> b;
  for (Index n : sizes) b.push_back(make_cloud<Width>(n, Shape::uniform, seed++).view());
  return b;
}

inline constexpr Shape all_shapes[] = {Shape::uniform, Shape::duplicates, Shape::collinear, Shape::all_equal,
                                       Shape::lattice};

}  // namespace pprl::test
