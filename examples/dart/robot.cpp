#include "robot.hpp"

#include <cstdlib>

#include <dart/common/Uri.hpp>
#include <dart/utils/urdf/DartLoader.hpp>

#include "pprl/core/error.hpp"

namespace pprl::dart_env {

dart::dynamics::SkeletonPtr load_urdf(const std::filesystem::path& urdf, const UrdfPackages& packages) {
  std::error_code ec;
  require<IoError>(std::filesystem::is_regular_file(urdf, ec), "load_urdf: no URDF file at '", urdf.string(), "'");
  using dart::utils::DartLoader;
  DartLoader::Options opt;
  opt.mDefaultRootJointType = DartLoader::RootJointType::FIXED;
  DartLoader loader(opt);
  for (const auto& [name, dir] : packages) {
    require<IoError>(std::filesystem::is_directory(dir, ec), "load_urdf: package '", name, "' of '", urdf.string(),
                     "': no folder at '", dir.string(), "'");
    loader.addPackageDirectory(name, dir.string());
  }
  const auto absolute = std::filesystem::absolute(urdf, ec);
  auto skeleton = loader.parseSkeleton(dart::common::Uri::createFromPath(ec ? urdf.string() : absolute.string()));
  require<IoError>(skeleton != nullptr, "load_urdf: DART could not load the robot of '", urdf.string(),
                   "' (see DART's messages above: a malformed file, an unknown package:// name, or a mesh that "
                   "did not load)");
  return skeleton;
}

std::optional<UrdfRobot> find_wam() {
  std::filesystem::path root = "/usr/share/doc/dart/data";
  if (const char* env = std::getenv("PPRL_DART_DATA"); env && *env) root = env;
  const auto dir = root / "urdf" / "wam";
  std::error_code ec;
  if (!std::filesystem::is_regular_file(dir / "wam.urdf", ec)) return std::nullopt;
  // its meshes are package://herb_description/meshes/wam/..., next to the URDF
  return UrdfRobot{dir / "wam.urdf", {{"herb_description", dir}}};
}

}  // namespace pprl::dart_env
