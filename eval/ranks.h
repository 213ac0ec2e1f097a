// The processes of an MPI job (`mpirun -np N evla ...`, `srun evla ...`), or this one process.
// MPI starts only when an MPI launcher started evla (its environment says so), so evla run on its
// own behaves as a build without MPI. Without EVLA_HAVE_MPI, a launch of several ranks is an error
// (each would run the whole job and write the same files).
#pragma once
#include <string>
#include <vector>

namespace evla::eval {

class Ranks {
 public:
  // The job's ranks; the first call starts MPI (and registers its finalization at exit).
  static const Ranks& world();

  int rank() const { return rank_; }
  int size() const { return size_; }
  bool root() const { return rank_ == 0; }
  bool distributed() const { return size_ > 1; }

  // Every rank's bytes on rank 0, in rank order; other ranks get an empty vector. Collective.
  std::vector<std::string> gather(const std::string& mine) const;
  // Rank 0's bytes on every rank. Collective.
  std::string broadcast(const std::string& from_root) const;
  // Prints "evla: error: rank R of N: message" and ends every rank of the job (exit status 1).
  [[noreturn]] void abort(const std::string& message) const;

 private:
  Ranks();
  int rank_ = 0, size_ = 1;
};

// The rank count an MPI launcher announced in the environment (OMPI_COMM_WORLD_SIZE, PMI_SIZE,
// SLURM_STEP_NUM_TASKS), 1 when none did.
int launched_ranks();

// Whether this build can run as several ranks (configured with MPI).
bool mpi_built();

}  // namespace evla::eval
