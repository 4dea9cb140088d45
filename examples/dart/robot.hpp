#pragma once
// Robots from URDF files, through DART's URDF loader (dart-utils-urdf), with the root link welded to the world.
#include <filesystem>
#include <map>
#include <optional>
#include <string>

#include <dart/dynamics/Skeleton.hpp>

namespace pprl::dart_env {

/// ROS package name -> the folder a `package://name/...` URI in the URDF resolves against (the folder that
/// holds the package's meshes/ etc.).
using UrdfPackages = std::map<std::string, std::filesystem::path>;

/// Loads the robot of a URDF file as a DART skeleton whose root joint is fixed (a WeldJoint at the world origin;
/// place it with skeleton->getRootJoint()->setTransformFromParentBodyNode). Its links carry the URDF's <visual>
/// shapes (VisualAspect, with the material colour) and its <collision> shapes (CollisionAspect and
/// DynamicsAspect) as separate shape nodes; a camera sees one or the other (SensingScene::Geometry). Throws
/// IoError naming the file when it does not exist or DART cannot parse it (a mesh that does not load makes the
/// parse fail too: DART prints which one).
dart::dynamics::SkeletonPtr load_urdf(const std::filesystem::path& urdf, const UrdfPackages& packages = {});

/// A URDF file and the packages it needs.
struct UrdfRobot {
  std::filesystem::path urdf;
  UrdfPackages packages;
};

/// The 7-DoF Barrett WAM arm shipped with DART's documentation data (Debian's dart-doc, scripts/setup.sh):
/// /usr/share/doc/dart/data/urdf/wam/wam.urdf with package herb_description -> its folder; or the copy under
/// $PPRL_DART_DATA/urdf/wam when that variable is set. Empty when the file is not there.
std::optional<UrdfRobot> find_wam();

}  // namespace pprl::dart_env
