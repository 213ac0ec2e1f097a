// evla: the command-line program. Each subcommand lives in its own cmd_*.cpp and registers itself
// with a static Registrar (tools/evla/command.h), so adding one touches no other file.
#include <CLI/CLI.hpp>
#include <cstdio>
#include <iostream>
#include <new>
#include <sstream>
#include <string>

#include "core/error.h"
#include "eval/ranks.h"
#include "tools/evla/checked_options.h"
#include "tools/evla/command.h"

namespace {
// Control bytes (other than newline and tab) written as \xNN: messages quote file contents,
// paths and arguments, and an escape sequence must not reach the terminal.
std::string printable(const std::string& what, std::string out = "") {
  for (const char* p = what.c_str(); *p; ++p) {
    const auto c = static_cast<unsigned char>(*p);
    if ((c < 0x20 && c != '\n' && c != '\t') || c == 0x7f) {
      char buf[8];
      std::snprintf(buf, sizeof(buf), "\\x%02x", c);
      out += buf;
    } else {
      out += static_cast<char>(c);
    }
  }
  return out;
}
void print_error(const char* what) { std::fprintf(stderr, "%s\n", printable(what, "evla: error: ").c_str()); }
}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"evla: ElegantVLA runtime: run, benchmark and validate VLA policies"};
  app.require_subcommand(1);
  app.set_version_flag("--version", "evla 0.1.0");
  for (auto& cmd : evla::tool::commands()) cmd.add(app);
  evla::tool::check_numeric_options(app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    // CLI11's own messages quote the arguments (e.g. "not expected: ..."): escaped like ours.
    std::ostringstream err;
    const int rc = app.exit(e, std::cout, err);
    std::fputs(printable(err.str()).c_str(), stderr);
    return rc;
  }
  try {
    for (auto& cmd : evla::tool::commands())
      if (cmd.selected && cmd.selected->parsed()) {
        // Only these split their work across the ranks of an MPI launch (docs/SCALING.md); any
        // other command would run once per rank, each writing the same outputs.
        const int ranks = evla::eval::launched_ranks();
        if (ranks > 1 && cmd.name != "eval" && cmd.name != "train-scheduler")
          throw evla::Error("evla " + cmd.name + " runs as one of " + std::to_string(ranks) +
                            " MPI ranks but does not split its work across ranks (only eval and train-scheduler "
                            "do; docs/SCALING.md): run it without mpirun / srun");
        return cmd.run();
      }
  } catch (const evla::Error& e) {
    print_error(e.what());
    return 1;
  } catch (const std::bad_alloc&) {
    // Sizes from a --config are estimated up front (--memory-limit); this is what remains.
    std::fprintf(stderr, "evla: error: out of memory (std::bad_alloc); a --config's weights are checked against --memory-limit, other sizes are not\n");
    return 1;
  } catch (const std::exception& e) {
    print_error(e.what());
    return 1;
  }
  return 0;
}
