#pragma once
// What a data-parallel learner needs of a group of processes (ranks) that train one model together: sums over
// every rank (all-reduce) and a gather of one value per rank. The core library stays free of any transport: this
// is an interface, implemented over MPI by pprl/mpi/mpi.hpp (the optional pprl::mpi target) and, for one process,
// by nothing at all (a null Collective* means "this process alone").
//
// Every rank must call the same collective operations in the same order with the same sizes; the sums must come
// out bit-identical on every rank (an implementation that cannot promise it reduces on one rank and broadcasts).
#include <cstdint>
#include <span>
#include <stdexcept>

#include "pprl/core/error.hpp"

namespace pprl {

class Collective {
 public:
  virtual ~Collective() = default;
  /// This process's rank in [0, size()).
  virtual int rank() const = 0;
  /// The number of ranks.
  virtual int size() const = 0;
  /// data[i] = the sum over the ranks of data[i], in place, the same bits on every rank.
  virtual void allreduce_sum(std::span<double> data) = 0;
  virtual void allreduce_sum(std::span<float> data) = 0;
  /// out[r] = rank r's value (out.size() == size()).
  virtual void allgather(std::uint64_t value, std::span<std::uint64_t> out) = 0;
};

/// A group of ranks that cannot go on together: a rank that left, or replicas that no longer agree.
class DistributedError : public std::runtime_error, public Error {
 public:
  using std::runtime_error::runtime_error;
  const char* what() const noexcept override { return std::runtime_error::what(); }
};

/// The number of ranks of a possibly null collective (null: one).
inline int world_size(const Collective* c) { return c ? c->size() : 1; }
/// The rank of this process in a possibly null collective (null: 0).
inline int world_rank(const Collective* c) { return c ? c->rank() : 0; }

}  // namespace pprl
