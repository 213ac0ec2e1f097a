#include "eval/ranks.h"

#include <cstdint>
#include <cstdio>
#include <cstdlib>

#include "core/error.h"

#ifdef EVLA_HAVE_MPI
// The C API only (Open MPI and MPICH otherwise pull in their deprecated C++ bindings).
#define OMPI_SKIP_MPICXX 1
#define MPICH_SKIP_MPICXX 1
#include <mpi.h>
#endif

namespace evla::eval {

int launched_ranks() {
  // Open MPI's mpirun, MPICH's (and srun --mpi=pmi2's) PMI, and a Slurm job step run by srun.
  for (const char* var : {"OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "SLURM_STEP_NUM_TASKS"}) {
    const char* v = std::getenv(var);
    if (!v || !*v) continue;
    char* end = nullptr;
    const long n = std::strtol(v, &end, 10);
    if (end && *end == '\0' && n >= 1) return static_cast<int>(n);
  }
  return 1;
}

bool mpi_built() {
#ifdef EVLA_HAVE_MPI
  return true;
#else
  return false;
#endif
}

Ranks::Ranks() {
  const int announced = launched_ranks();
#ifdef EVLA_HAVE_MPI
  if (announced > 1) {
    int provided = 0;
    if (MPI_Init_thread(nullptr, nullptr, MPI_THREAD_FUNNELED, &provided) != MPI_SUCCESS)
      throw Error("MPI_Init_thread failed (the launcher announced " + std::to_string(announced) + " ranks)");
    std::atexit([] {
      int finalized = 0;
      MPI_Finalized(&finalized);
      if (!finalized) MPI_Finalize();
    });
    MPI_Comm_rank(MPI_COMM_WORLD, &rank_);
    MPI_Comm_size(MPI_COMM_WORLD, &size_);
  }
#else
  if (announced > 1)
    throw Error("evla runs as one of " + std::to_string(announced) +
                " ranks of an MPI launch, but this build has no MPI (configure with -DEVLA_MPI=ON and libopenmpi-dev "
                "installed; docs/SCALING.md): every rank would run the whole job");
#endif
}

const Ranks& Ranks::world() {
  static const Ranks ranks;
  return ranks;
}

std::vector<std::string> Ranks::gather(const std::string& mine) const {
  if (!distributed()) return {mine};
#ifdef EVLA_HAVE_MPI
  // Sizes first, then the bytes (MPI counts are int: one rank's share must stay under 2 GiB).
  if (mine.size() > static_cast<size_t>(INT32_MAX)) abort("gather: more than 2 GiB from one rank");
  const int n = static_cast<int>(mine.size());
  std::vector<int> sizes(root() ? size_ : 0), offsets;
  MPI_Gather(&n, 1, MPI_INT, sizes.data(), 1, MPI_INT, 0, MPI_COMM_WORLD);
  std::string all;
  if (root()) {
    offsets.resize(size_);
    long long total = 0;
    for (int r = 0; r < size_; ++r) {
      if (total > INT32_MAX) abort("gather: more than 2 GiB in all");
      offsets[r] = static_cast<int>(total);
      total += sizes[r];
    }
    if (total > INT32_MAX) abort("gather: more than 2 GiB in all");
    all.resize(static_cast<size_t>(total));
  }
  MPI_Gatherv(mine.data(), n, MPI_CHAR, all.data(), sizes.data(), offsets.data(), MPI_CHAR, 0, MPI_COMM_WORLD);
  std::vector<std::string> out;
  if (root())
    for (int r = 0; r < size_; ++r) out.push_back(all.substr(offsets[r], sizes[r]));
  return out;
#else
  return {mine};
#endif
}

std::string Ranks::broadcast(const std::string& from_root) const {
  if (!distributed()) return from_root;
#ifdef EVLA_HAVE_MPI
  if (root() && from_root.size() > static_cast<size_t>(INT32_MAX)) abort("broadcast: more than 2 GiB");
  int n = root() ? static_cast<int>(from_root.size()) : 0;
  MPI_Bcast(&n, 1, MPI_INT, 0, MPI_COMM_WORLD);
  std::string out = root() ? from_root : std::string(static_cast<size_t>(n), '\0');
  MPI_Bcast(out.data(), n, MPI_CHAR, 0, MPI_COMM_WORLD);
  return out;
#else
  return from_root;
#endif
}

void Ranks::abort(const std::string& message) const {
  std::fprintf(stderr, "evla: error: rank %d of %d: %s\n", rank_, size_, message.c_str());
  std::fflush(stderr);
#ifdef EVLA_HAVE_MPI
  if (distributed()) MPI_Abort(MPI_COMM_WORLD, 1);
#endif
  std::exit(1);
}

}  // namespace evla::eval
