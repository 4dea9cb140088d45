#pragma once
// nn::Frozen<Module>: an inference-only copy of a model (an encoder, or rl::InferencePolicy), for acting (a
// robot's control loop, evaluation episodes). It owns a copy of the model's parameters and switches on their
// inference packs (Param::pack): the layers' weight products (Linear, the attention's in-projection) then pack
// each weight into the built-in GEMM's panel layout once, on the first forward, instead of on every call. At
// batch 1 those products have few rows (50 tokens), and packing the weights on every call is a large part of
// the time. The results are the same bits as the model's own forward.
//
// The copy is a snapshot: training the original afterwards does not change it (build a new Frozen to act with
// newer weights). Nothing can write its weights (module() is const), so its packs never go stale; copying the
// Frozen copies the weights and packs them again on the copy's first forward. Like the model, one Frozen serves
// one thread at a time (its workspaces and packs are its own): give each acting thread its own copy.
#include <string>
#include <utility>

#include "pprl/nn/gemm.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

template <class Module>
class Frozen {
 public:
  explicit Frozen(const Module& m) : m_(m) { enable_packs(); }
  Frozen(const Frozen& o) : m_(o.m_) { enable_packs(); }
  Frozen& operator=(const Frozen& o) {
    if (this != &o) {
      m_ = o.m_;  // turns the packs off (a Param's pack is never copied) ...
      enable_packs();  // ... and on again, empty
    }
    return *this;
  }

  /// The model's forward (pass Mode::eval to act). The first call packs the weights (and allocates); later
  /// calls do not, unless the GEMM blocking or matmul precision has changed since.
  template <class... Args>
  decltype(auto) forward(Args&&... args) {
    return m_.forward(std::forward<Args>(args)...);
  }

  /// The model's act, for a model that acts (rl::InferencePolicy: the encoder and the actor).
  template <class... Args>
    requires requires(Module& m, Args&&... args) { m.act(std::forward<Args>(args)...); }
  decltype(auto) act(Args&&... args) {
    return m_.act(std::forward<Args>(args)...);
  }

  /// The frozen model, read-only.
  const Module& module() const { return m_; }

 private:
  void enable_packs() {
    m_.for_each_param([](const std::string&, auto& p) { p.pack.set_enabled(true); });
  }
  Module m_;
};

}  // namespace pprl::nn
