#pragma once
// Chamfer distance between small point sets (the PPRL+Aux reconstruction loss compares each predicted patch of
// 32 points with its ground-truth patch): for every point of one set, the squared distance to the nearest point
// of the other set and that point's index (the lowest index on ties), in both directions. The SIMD kernel
// broadcasts one point and sweeps the other set 16 (AVX-512) lanes at a time; reference.hpp has the plain loop.
#include <algorithm>
#include <cstdint>
#include <limits>
#include <vector>

#include "pprl/kernels/simd.hpp"

namespace pprl::kernels {

/// Scratch floats nearest_neighbours(..., scratch) needs for a target set of nb points: b's x, y and z, each
/// padded to a whole number of SIMD batches.
template <class T = float, class A = DefaultArch>
constexpr Index nearest_scratch_size(Index nb) {
  constexpr Index L = static_cast<Index>(xsimd::batch<T, A>::size);
  return 3 * ((nb + L - 1) / L * L);
}

/// Nearest neighbours from set a (na points) into set b (nb points), both [n, stride] row-major with xyz first:
/// dist[i] = min_j |a_i - b_j|^2 and idx[i] = its lowest argmin. `scratch` holds nearest_scratch_size(nb)
/// values, 64-byte aligned, owned by the caller (on the stack for small fixed sets): this overload never
/// allocates, so its cost does not depend on which thread calls it or whether that thread called it before.
template <class T = float, class A = DefaultArch>
void nearest_neighbours(const T* a, Index na, Index sa, const T* b, Index nb, Index sb, T* dist, Index* idx,
                        T* scratch) {
  require(nb > 0, "chamfer: the target set is empty");
  require(reinterpret_cast<std::uintptr_t>(scratch) % 64 == 0,
          "nearest_neighbours: the scratch buffer is not 64-byte aligned");
  using Bt = xsimd::batch<T, A>;
  constexpr Index L = static_cast<Index>(Bt::size);
  const Index padded = (nb + L - 1) / L * L;
  T* bx = scratch;
  T* by = scratch + padded;
  T* bz = scratch + 2 * padded;
  const auto inf = std::numeric_limits<T>::infinity();
  std::fill(scratch, scratch + 3 * padded, inf);
  for (Index j = 0; j < nb; ++j) {
    bx[j] = b[j * sb];
    by[j] = b[j * sb + 1];
    bz[j] = b[j * sb + 2];
  }
  alignas(64) T lane_iota[L];
  for (Index l = 0; l < L; ++l) lane_iota[l] = static_cast<T>(l);
  const Bt iota = Bt::load_aligned(lane_iota);
  for (Index i = 0; i < na; ++i) {
    const Bt px(a[i * sa]), py(a[i * sa + 1]), pz(a[i * sa + 2]);
    Bt best(inf), best_j(T(0));
    for (Index j = 0; j < padded; j += L) {
      const Bt d = squared_distance(Bt::load_aligned(bx + j) - px, Bt::load_aligned(by + j) - py,
                                    Bt::load_aligned(bz + j) - pz);
      const auto lt = d < best;  // strict: the first (lowest j) minimum per lane
      best = xsimd::select(lt, d, best);
      best_j = xsimd::select(lt, iota + Bt(static_cast<T>(j)), best_j);
    }
    alignas(64) T bv[L], bj[L];
    best.store_aligned(bv);
    best_j.store_aligned(bj);
    T v = bv[0];
    Index arg = static_cast<Index>(bj[0]);
    for (Index l = 1; l < L; ++l) {
      const auto jl = static_cast<Index>(bj[l]);
      if (bv[l] < v || (bv[l] == v && jl < arg)) {
        v = bv[l];
        arg = jl;
      }
    }
    dist[i] = v;
    idx[i] = arg;
  }
}

/// The same with the scratch in a thread_local buffer: convenient, but it allocates on a thread's first call and
/// whenever nb grows past what that thread has seen. Code with a steady-state promise passes its own scratch.
template <class T = float, class A = DefaultArch>
void nearest_neighbours(const T* a, Index na, Index sa, const T* b, Index nb, Index sb, T* dist, Index* idx) {
  require(nb > 0, "chamfer: the target set is empty");
  thread_local AlignedVector<T> scratch;
  const auto need = static_cast<std::size_t>(nearest_scratch_size<T, A>(nb));
  if (scratch.size() < need) scratch.resize(need);
  nearest_neighbours<T, A>(a, na, sa, b, nb, sb, dist, idx, scratch.data());
}

/// Both directions of the Chamfer distance between a and b: a->b into (dist_ab, idx_ab), b->a into
/// (dist_ba, idx_ba). Returns mean(dist_ab) + mean(dist_ba), the squared-L2 Chamfer distance of the reference.
template <class T = float, class A = DefaultArch>
T chamfer(const T* a, Index na, Index sa, const T* b, Index nb, Index sb, T* dist_ab, Index* idx_ab, T* dist_ba,
          Index* idx_ba) {
  require(na > 0 && nb > 0, "chamfer: both sets need points");
  nearest_neighbours<T, A>(a, na, sa, b, nb, sb, dist_ab, idx_ab);
  nearest_neighbours<T, A>(b, nb, sb, a, na, sa, dist_ba, idx_ba);
  double s1 = 0, s2 = 0;
  for (Index i = 0; i < na; ++i) s1 += dist_ab[i];
  for (Index j = 0; j < nb; ++j) s2 += dist_ba[j];
  return static_cast<T>(s1 / static_cast<double>(na) + s2 / static_cast<double>(nb));
}

}  // namespace pprl::kernels
