#pragma once
// Triangle meshes made in code (a box, a tessellated sphere) and DART MeshShapes built from them in memory,
// without a file: for tests, benchmarks and scenes that want a mesh of known geometry.
#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <memory>
#include <vector>

#include <dart/dynamics/MeshShape.hpp>

namespace pprl::dart_env {

/// Vertices and triangles (indices into the vertices, counter-clockwise seen from outside).
struct TriangleMesh {
  std::vector<Eigen::Vector3d> vertices;
  std::vector<std::array<std::uint32_t, 3>> triangles;
};

/// The box [-size/2, size/2] as 12 triangles over its 8 corners.
TriangleMesh box_mesh(const Eigen::Vector3d& size);
/// A UV sphere about the origin: `stacks` bands from pole to pole and `slices` around the z axis, so
/// 2 slices (stacks - 1) triangles (stacks >= 2, slices >= 3). Its vertices lie on the sphere; the flat
/// triangles between them lie inside it.
TriangleMesh sphere_mesh(double radius, int stacks, int slices);

/// A DART MeshShape holding the mesh (an assimp scene made in memory, vertices stored in float as assimp does),
/// drawn at `scale`.
std::shared_ptr<dart::dynamics::MeshShape> mesh_shape(const TriangleMesh& mesh,
                                                      const Eigen::Vector3d& scale = Eigen::Vector3d::Ones());

}  // namespace pprl::dart_env
