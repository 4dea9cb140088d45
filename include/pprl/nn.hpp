#pragma once
// All neural building blocks.
#include "pprl/nn/activation.hpp"
#include "pprl/nn/attention.hpp"
#include "pprl/nn/frozen.hpp"
#include "pprl/nn/init.hpp"
#include "pprl/nn/linear.hpp"
#include "pprl/nn/mlp.hpp"
#include "pprl/nn/norm.hpp"
#include "pprl/nn/optim.hpp"
#include "pprl/nn/pooling.hpp"
#include "pprl/nn/positional.hpp"
#include "pprl/nn/tensor.hpp"
#include "pprl/nn/transformer.hpp"
