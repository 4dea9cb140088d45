#pragma once
// Plain scalar reference implementations of the kernels, written for clarity: the tests check the SIMD kernels
// against them index for index, and the benchmarks use them as the baseline. They read the row-major
// (array-of-structs) cloud directly and use the same squared_distance as the fast kernels.
#include <algorithm>
#include <limits>
#include <utility>
#include <vector>

#include "pprl/kernels/knn.hpp"
#include "pprl/kernels/simd.hpp"

namespace pprl::kernels::reference {

/// Farthest point sampling, the textbook loop (as in pytorch3d / PCL / Open3D): m local indices.
template <class T = float, int Width, class S>
std::vector<Index> farthest_point_sample(CloudView<Width, S> cloud, Index m, Index start = 0) {
  const Index n = cloud.n;
  require(m >= 1 && m <= n && start >= 0 && start < n, "reference fps: bad m or start");
  std::vector<T> min_dist(static_cast<std::size_t>(n), std::numeric_limits<T>::infinity());
  std::vector<Index> out{start};
  Index current = start;
  for (Index s = 1; s < m; ++s) {
    const T cx = static_cast<T>(cloud(current, 0)), cy = static_cast<T>(cloud(current, 1)),
            cz = static_cast<T>(cloud(current, 2));
    Index best = 0;
    T best_d = T(-1);
    for (Index i = 0; i < n; ++i) {
      const T d = squared_distance(static_cast<T>(cloud(i, 0)) - cx, static_cast<T>(cloud(i, 1)) - cy,
                                   static_cast<T>(cloud(i, 2)) - cz);
      min_dist[i] = std::min(min_dist[i], d);
      if (min_dist[i] > best_d) {  // strict: the lowest index wins ties
        best_d = min_dist[i];
        best = i;
      }
    }
    current = best;
    out.push_back(current);
  }
  return out;
}

/// k nearest neighbours of the point `query` (a local index) by full sort of (distance, index) pairs.
template <int K, class T = float, int Width, class S>
std::vector<Index> knn(CloudView<Width, S> cloud, Index query, ShortCloud short_cloud = ShortCloud::error,
                       std::vector<T>* dist = nullptr) {
  const Index n = cloud.n;
  require(n >= K || short_cloud == ShortCloud::repeat_nearest, "reference knn: cloud smaller than k");
  const T qx = static_cast<T>(cloud(query, 0)), qy = static_cast<T>(cloud(query, 1)),
          qz = static_cast<T>(cloud(query, 2));
  std::vector<std::pair<T, Index>> all;
  for (Index i = 0; i < n; ++i)
    all.emplace_back(squared_distance(static_cast<T>(cloud(i, 0)) - qx, static_cast<T>(cloud(i, 1)) - qy,
                                      static_cast<T>(cloud(i, 2)) - qz),
                     i);
  std::sort(all.begin(), all.end());  // by distance, then by index
  std::vector<Index> out;
  if (dist) dist->clear();
  for (Index s = 0; s < K; ++s) {
    const auto& e = all[static_cast<std::size_t>(s % n)];
    out.push_back(e.second);
    if (dist) dist->push_back(e.first);
  }
  return out;
}

}  // namespace pprl::kernels::reference

namespace pprl::kernels::reference {

/// Nearest neighbour of each point of a in b by a full scan: squared distance and the lowest argmin.
template <class T = float>
void nearest_neighbours(const T* a, Index na, Index sa, const T* b, Index nb, Index sb, T* dist, Index* idx) {
  for (Index i = 0; i < na; ++i) {
    T best = std::numeric_limits<T>::infinity();
    Index arg = 0;
    for (Index j = 0; j < nb; ++j) {
      const T d = squared_distance(b[j * sb] - a[i * sa], b[j * sb + 1] - a[i * sa + 1], b[j * sb + 2] - a[i * sa + 2]);
      if (d < best) {
        best = d;
        arg = j;
      }
    }
    dist[i] = best;
    idx[i] = arg;
  }
}

}  // namespace pprl::kernels::reference
