#include "meshes.hpp"

#include <cmath>

#include <assimp/scene.h>

#include "pprl/core/error.hpp"

namespace pprl::dart_env {

TriangleMesh box_mesh(const Eigen::Vector3d& size) {
  require(size.minCoeff() > 0.0 && size.allFinite(), "box_mesh: the size must be positive, got ", size.transpose());
  TriangleMesh m;
  const Eigen::Vector3d h = 0.5 * size;
  for (int i = 0; i < 8; ++i)  // corner i: bit 0 -> +x, bit 1 -> +y, bit 2 -> +z
    m.vertices.emplace_back((i & 1) ? h.x() : -h.x(), (i & 2) ? h.y() : -h.y(), (i & 4) ? h.z() : -h.z());
  // each face as two triangles, counter-clockwise seen from outside
  const std::uint32_t faces[6][4] = {{0, 4, 6, 2}, {1, 3, 7, 5},   // -x, +x
                                     {0, 1, 5, 4}, {2, 6, 7, 3},   // -y, +y
                                     {0, 2, 3, 1}, {4, 5, 7, 6}};  // -z, +z
  for (const auto& f : faces) {
    m.triangles.push_back({f[0], f[1], f[2]});
    m.triangles.push_back({f[0], f[2], f[3]});
  }
  return m;
}

TriangleMesh sphere_mesh(double radius, int stacks, int slices) {
  require(radius > 0.0 && stacks >= 2 && slices >= 3, "sphere_mesh: need radius > 0, stacks >= 2, slices >= 3, got ",
          radius, ", ", stacks, ", ", slices);
  TriangleMesh m;
  m.vertices.emplace_back(0, 0, radius);  // north pole: 0
  for (int i = 1; i < stacks; ++i) {
    const double theta = M_PI * i / stacks;
    for (int j = 0; j < slices; ++j) {
      const double phi = 2 * M_PI * j / slices;
      m.vertices.emplace_back(radius * std::sin(theta) * std::cos(phi), radius * std::sin(theta) * std::sin(phi),
                              radius * std::cos(theta));
    }
  }
  const auto south = static_cast<std::uint32_t>(m.vertices.size());
  m.vertices.emplace_back(0, 0, -radius);
  auto ring = [&](int i, int j) {  // vertex j of ring i (1 .. stacks - 1)
    return static_cast<std::uint32_t>(1 + (i - 1) * slices + (j % slices));
  };
  for (int j = 0; j < slices; ++j) m.triangles.push_back({0, ring(1, j), ring(1, j + 1)});
  for (int i = 1; i + 1 < stacks; ++i)
    for (int j = 0; j < slices; ++j) {
      m.triangles.push_back({ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)});
      m.triangles.push_back({ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)});
    }
  for (int j = 0; j < slices; ++j) m.triangles.push_back({south, ring(stacks - 1, j + 1), ring(stacks - 1, j)});
  return m;
}

std::shared_ptr<dart::dynamics::MeshShape> mesh_shape(const TriangleMesh& mesh, const Eigen::Vector3d& scale) {
  require(!mesh.vertices.empty() && !mesh.triangles.empty(), "mesh_shape: an empty mesh");
  for (const auto& t : mesh.triangles)
    for (auto i : t)
      require(i < mesh.vertices.size(), "mesh_shape: a triangle refers to vertex ", i, " of ", mesh.vertices.size());
  // The scene is owned by the MeshShape, which frees it with aiReleaseImport: a scene not made by an importer
  // is then deleted with `delete`, and aiScene's destructor frees its meshes, materials and nodes.
  auto* scene = new aiScene;
  scene->mNumMaterials = 1;
  scene->mMaterials = new aiMaterial*[1]{new aiMaterial};
  auto* m = new aiMesh;
  m->mPrimitiveTypes = aiPrimitiveType_TRIANGLE;
  m->mMaterialIndex = 0;
  m->mNumVertices = static_cast<unsigned>(mesh.vertices.size());
  m->mVertices = new aiVector3D[m->mNumVertices];
  for (unsigned i = 0; i < m->mNumVertices; ++i) {
    const auto& v = mesh.vertices[i];
    m->mVertices[i] = aiVector3D(static_cast<ai_real>(v.x()), static_cast<ai_real>(v.y()), static_cast<ai_real>(v.z()));
  }
  m->mNumFaces = static_cast<unsigned>(mesh.triangles.size());
  m->mFaces = new aiFace[m->mNumFaces];
  for (unsigned f = 0; f < m->mNumFaces; ++f) {
    m->mFaces[f].mNumIndices = 3;
    m->mFaces[f].mIndices = new unsigned[3];
    for (int c = 0; c < 3; ++c) m->mFaces[f].mIndices[c] = mesh.triangles[f][static_cast<std::size_t>(c)];
  }
  scene->mNumMeshes = 1;
  scene->mMeshes = new aiMesh*[1]{m};
  scene->mRootNode = new aiNode("mesh");
  scene->mRootNode->mNumMeshes = 1;
  scene->mRootNode->mMeshes = new unsigned[1]{0};
  return std::make_shared<dart::dynamics::MeshShape>(scale, scene);
}

}  // namespace pprl::dart_env
