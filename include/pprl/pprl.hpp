#pragma once
// pprl: PointPatchRL (Gyenes et al., CoRL 2024) as a header-only C++20 library. The umbrella header.
#include "pprl/core/error.hpp"
#include "pprl/core/parallel.hpp"
#include "pprl/core/random.hpp"
#include "pprl/cloud/batch.hpp"
#include "pprl/cloud/preprocess.hpp"
#include "pprl/kernels/fps.hpp"
#include "pprl/kernels/knn.hpp"
