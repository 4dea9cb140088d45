#pragma once
// Helpers of data-parallel training over the ranks of a Collective (see Sac::set_collective): each rank's seed,
// a fingerprint of an agent's replica, and the check that every rank's replica is the same.
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

#include "pprl/core/collective.hpp"
#include "pprl/core/random.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::rl {

/// The seed of rank `rank` in a run seeded `seed`: the run's own seed on rank 0 (so that one rank is the
/// single-process run), then seed + rank * 2^48, so that ranks' training episodes (seeded base, base + 1, ...)
/// never meet for fewer than 2^48 episodes per rank.
inline std::uint64_t rank_seed(std::uint64_t seed, int rank) {
  require(rank >= 0 && rank < (1 << 14), "rank_seed: rank ", rank, " outside [0, 16384)");
  return seed + (static_cast<std::uint64_t>(rank) << 48);
}

/// A 64-bit fingerprint (FNV-1a) of everything of the agent that its replicas must share: every parameter and
/// buffer value, every generator's state and the update count.
template <class SacT>
std::uint64_t replica_hash(SacT& sac) {
  std::uint64_t h = 0xcbf29ce484222325ull;
  auto bytes = [&](const void* p, std::size_t n) {
    const auto* c = static_cast<const unsigned char*>(p);
    for (std::size_t i = 0; i < n; ++i) h = (h ^ c[i]) * 0x100000001b3ull;
  };
  using T = typename SacT::T;
  sac.for_each_param([&](const std::string&, nn::Param<T>& p) {
    bytes(p.value.data(), sizeof(T) * static_cast<std::size_t>(p.value.size()));
  });
  sac.for_each_buffer([&](const std::string&, nn::Buffer<T>& b) {
    bytes(b.value.data(), sizeof(T) * static_cast<std::size_t>(b.value.size()));
  });
  sac.for_each_rng([&](const std::string&, Rng& r) {
    const auto st = r.state().pack();
    bytes(st.data(), sizeof st);
  });
  bytes(&sac.updates, sizeof sac.updates);
  return h;
}

/// Throws DistributedError on every rank, naming the ranks whose replica differs from rank 0's, unless every
/// rank's agent is the same (replica_hash); `when` says at which point of the run (for the message).
template <class SacT>
void check_replicas(SacT& sac, Collective& world, const std::string& when) {
  std::vector<std::uint64_t> all(static_cast<std::size_t>(world.size()));
  world.allgather(replica_hash(sac), all);
  std::string differ;
  for (std::size_t r = 1; r < all.size(); ++r)
    if (all[r] != all[0]) differ += (differ.empty() ? "" : ", ") + std::to_string(r);
  if (!differ.empty())
    throw DistributedError(pprl::detail::cat("the replicas of the agent differ ", when, ": rank(s) ", differ,
                                       " no longer hold rank 0's parameters, buffers or generators (every rank must "
                                       "build the agent the same way and take the same share of every batch)"));
}

}  // namespace pprl::rl
