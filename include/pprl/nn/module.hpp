#pragma once
// What the training code (optimisers, clipping, Polyak averaging, checkpoints, the data-parallel update, the
// training loop) needs of a module, as concepts (every network of the library is a Module; the encoders are
// CachedModule and StochasticModule).
#include <string>

namespace pprl::nn {

/// What the training code needs of a module: its named parameters and buffers, visited in a fixed order
/// (for_each_param(f, prefix) calls f(name, Param<T>&), for_each_buffer(f, prefix) f(name, Buffer<T>&)).
template <class M>
concept Module = requires(M& m, const std::string& prefix) {
  m.for_each_param([](const std::string&, auto&) {}, prefix);
  m.for_each_buffer([](const std::string&, auto&) {}, prefix);
};
/// A module whose backward pass takes what its forward pass kept, in a Cache of its own.
template <class M>
concept CachedModule = Module<M> && requires { typename M::Cache; };
/// A module that draws random numbers (sampling starts, dropout, masks): its generators, named, so that the
/// checkpoints and the data-parallel code can save, restore and reseed them (for_each_rng(f, prefix) calls
/// f(name, Rng&)).
template <class M>
concept StochasticModule = Module<M> && requires(M& m, const std::string& prefix) {
  m.for_each_rng([](const std::string&, auto&) {}, prefix);
};

}  // namespace pprl::nn
