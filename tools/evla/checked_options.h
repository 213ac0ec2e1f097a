// Every numeric command-line option goes through the runtime's one checked number parser
// (core/checked_input.h): CLI11 alone takes " 8", "0x40", "010" (octal 8), "-1" for an
// unsigned option, and "nan", "inf" or "1e999" for a float one.
#pragma once
#include <CLI/CLI.hpp>

namespace evla::tool {

// Adds the check to every integer and float option of `app` and its subcommands, recursively.
// Call after all options are added and before parsing.
void check_numeric_options(CLI::App& app);

// Before a long run: throws Error("<flag> '<path>': <reason>") when `path` (not empty) cannot be
// written (missing or read-only folder, a folder, a read-only file). The run's final write is
// still checked (a full disk shows only then).
void check_output_path(const std::string& flag, const std::string& path);

}  // namespace evla::tool
