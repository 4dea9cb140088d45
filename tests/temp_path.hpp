#pragma once
// A path in the temporary directory that no other test process uses: CTest runs tests in parallel, and the
// _onednn variants run the same binaries at the same time as the plain ones.
#include <unistd.h>

#include <filesystem>
#include <string>

namespace pprl::test {

inline std::filesystem::path unique_temp_path(const std::string& name) {
  return std::filesystem::temp_directory_path() / ("pprl_" + std::to_string(::getpid()) + "_" + name);
}

}  // namespace pprl::test
