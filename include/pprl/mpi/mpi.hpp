#pragma once
// pprl over MPI (the optional pprl::mpi target, CMake option PPRL_WITH_MPI): a Collective on an MPI communicator
// for data-parallel training (Sac::set_collective, Trainer), the process's MPI session, and the way a rank ends
// the whole job when it cannot go on. Only this header includes <mpi.h>; the core library knows nothing of MPI.
//
// The sums are MPI_Allreduce(MPI_SUM) on the communicator. Open MPI's reduction algorithms (recursive doubling,
// ring, Rabenseifner) reduce each element once, or add the same two operands in either order (IEEE addition is
// commutative), so every rank receives the same bits; Trainer checks that the replicas agree every log_every
// steps in any case (rl::check_replicas), and a disagreement ends the run with the ranks named.
#include <mpi.h>

#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <span>
#include <string>

#include "pprl/core/collective.hpp"

namespace pprl::mpi {

/// MPI_Init_thread (MPI_THREAD_FUNNELED: only the thread that called it calls MPI; pprl's worker threads never do)
/// and MPI_Finalize, unless MPI was already initialised by the program.
class Session {
 public:
  Session(int& argc, char**& argv) {
    int ready = 0;
    MPI_Initialized(&ready);
    if (!ready) {
      int provided = 0;
      MPI_Init_thread(&argc, &argv, MPI_THREAD_FUNNELED, &provided);
      owner_ = true;
      require<DistributedError>(provided >= MPI_THREAD_FUNNELED, "MPI: the library gives thread level ", provided,
                                ", pprl needs MPI_THREAD_FUNNELED");
    }
  }
  Session(const Session&) = delete;
  Session& operator=(const Session&) = delete;
  ~Session() {
    int done = 0;
    MPI_Finalized(&done);
    if (owner_ && !done) MPI_Finalize();
  }

 private:
  bool owner_ = false;
};

/// A Collective over the ranks of an MPI communicator (a duplicate of it, so that pprl's messages never meet the
/// program's), counting what it moves: calls, bytes all-reduced per rank, and seconds inside MPI.
class World : public Collective {
 public:
  explicit World(MPI_Comm comm = MPI_COMM_WORLD) {
    check(MPI_Comm_dup(comm, &comm_), "MPI_Comm_dup");
    MPI_Comm_set_errhandler(comm_, MPI_ERRORS_RETURN);
    MPI_Comm_rank(comm_, &rank_);
    MPI_Comm_size(comm_, &size_);
  }
  World(const World&) = delete;
  World& operator=(const World&) = delete;
  ~World() override {
    int done = 0;
    MPI_Finalized(&done);
    if (!done) MPI_Comm_free(&comm_);
  }

  int rank() const override { return rank_; }
  int size() const override { return size_; }
  void allreduce_sum(std::span<double> data) override { reduce(data.data(), data.size(), MPI_DOUBLE, sizeof(double)); }
  void allreduce_sum(std::span<float> data) override { reduce(data.data(), data.size(), MPI_FLOAT, sizeof(float)); }
  void allgather(std::uint64_t value, std::span<std::uint64_t> out) override {
    require(out.size() == static_cast<std::size_t>(size_), "mpi::World::allgather: room for ", out.size(),
            " values, the world has ", size_, " ranks");
    const auto t0 = Clock::now();
    check(MPI_Allgather(&value, 1, MPI_UINT64_T, out.data(), 1, MPI_UINT64_T, comm_), "MPI_Allgather");
    stats_.gather_seconds += seconds_since(t0);
    ++stats_.gathers;
  }
  /// Waits for every rank.
  void barrier() { check(MPI_Barrier(comm_), "MPI_Barrier"); }
  MPI_Comm comm() const { return comm_; }

  /// What this rank has moved so far.
  struct Stats {
    std::int64_t allreduces = 0, gathers = 0;
    std::int64_t bytes = 0;        ///< the all-reduced buffers' sizes, summed over the calls
    double allreduce_seconds = 0;  ///< inside MPI_Allreduce (waiting for slower ranks included)
    double gather_seconds = 0;
  };
  const Stats& stats() const { return stats_; }
  void reset_stats() { stats_ = Stats{}; }

 private:
  using Clock = std::chrono::steady_clock;
  static double seconds_since(Clock::time_point t0) {
    return std::chrono::duration<double>(Clock::now() - t0).count();
  }
  void reduce(void* data, std::size_t n, MPI_Datatype type, std::size_t bytes) {
    if (n == 0) return;
    require(n <= static_cast<std::size_t>(INT32_MAX), "mpi::World::allreduce_sum: ", n, " values in one call");
    const auto t0 = Clock::now();
    check(MPI_Allreduce(MPI_IN_PLACE, data, static_cast<int>(n), type, MPI_SUM, comm_), "MPI_Allreduce");
    stats_.allreduce_seconds += seconds_since(t0);
    ++stats_.allreduces;
    stats_.bytes += static_cast<std::int64_t>(n * bytes);
  }
  void check(int code, const char* call) const {
    if (code == MPI_SUCCESS) return;
    char text[MPI_MAX_ERROR_STRING];
    int len = 0;
    MPI_Error_string(code, text, &len);
    throw DistributedError(detail::cat(call, " failed on rank ", rank_, " of ", size_, ": ", std::string(text, len)));
  }
  MPI_Comm comm_ = MPI_COMM_NULL;
  int rank_ = 0, size_ = 1;
  Stats stats_;
};

/// Ends the whole job from this rank: prints "<program>: rank r of n: <why>" to stderr and calls MPI_Abort, which
/// stops every rank (mpirun and srun then report the rank that called it). For a rank that cannot go on (an
/// exception, a diverged replica) while the others wait for it in a collective.
[[noreturn]] inline void abort_job(const char* program, const std::string& why, int code = 1) {
  int rank = 0, size = 1, ready = 0;
  MPI_Initialized(&ready);
  if (ready) {
    MPI_Comm_rank(MPI_COMM_WORLD, &rank);
    MPI_Comm_size(MPI_COMM_WORLD, &size);
  }
  std::fprintf(stderr, "%s: rank %d of %d: %s\n", program, rank, size, why.c_str());
  std::fflush(stderr);
  if (ready) MPI_Abort(MPI_COMM_WORLD, code);
  std::exit(code);
}

}  // namespace pprl::mpi
