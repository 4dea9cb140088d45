// Prints a fingerprint of episodes of every task under several options: every observation's cloud and state
// bits, reward, flags, progress and the true state. Built against the old and the new adapter; diff the output.
#include <cstdio>
#include <cstring>
#include <cstdint>
#include "tasks.hpp"
#include "pprl/core/random.hpp"
using namespace pprl::dart_env;

static std::uint64_t h = 1469598103934665603ull;
static void mix(const void* p, std::size_t n) {
  const unsigned char* c = static_cast<const unsigned char*>(p);
  for (std::size_t i = 0; i < n; ++i) { h ^= c[i]; h *= 1099511628211ull; }
}
template <class T> static void mixv(const T& v) { mix(&v, sizeof v); }

int main() {
  int variant = 0;
  for (int t = 0; t < 3; ++t)
    for (int opts = 0; opts < 4; ++opts) {
      EnvOptions o;
      o.task = static_cast<Task>(t);
      o.camera_width = o.camera_height = 20;
      if (opts == 1) { o.geometry = Geometry::held_out; o.frame = Frame::world; }
      if (opts == 2) { o.frame = Frame::camera; o.camera_jitter_angle = 0.05; o.target_points = 5; o.geometries = 3; }
      if (opts == 3) { o.geometry = Geometry::held_out; o.time_limit = 30; o.max_points = 64; o.voxel = 0.0; }
      DartEnv env(o);
      for (std::uint64_t seed : {0ull, 7ull, 123456789ull}) {
        h = 1469598103934665603ull;
        auto obs = env.reset(seed);
        mix(obs.cloud.values().data(), obs.cloud.values().size() * sizeof(float));
        mix(obs.state.data(), sizeof obs.state);
        pprl::Rng rng(seed ^ 0xABCDEF);
        int steps = 0;
        double ret = 0;
        for (;;) {
          std::array<float, kJoints> a{};
          for (auto& x : a) x = static_cast<float>(rng.uniform(-1, 1));
          if (steps % 3 == 0) a = {0.3f, 0.8f, 0.9f, 0.6f};
          auto r = env.step(a);
          ++steps;
          ret += r.reward;
          mix(r.observation.cloud.values().data(), r.observation.cloud.values().size() * sizeof(float));
          mix(r.observation.state.data(), sizeof r.observation.state);
          mixv(r.reward); mixv(r.terminated); mixv(r.truncated); mixv(r.success);
          const double p = env.progress(); mixv(p);
          const auto tip = env.fingertip(); mixv(tip);
          const auto tg = env.target(); mixv(tg);
          if (t == 1) { const auto b = env.box_position(); mixv(b); }
          if (t == 2) { const auto hp = env.handle_point(); mixv(hp); const double tr = env.drawer_travel(); mixv(tr); }
          const auto raw = env.raw_points(); mix(raw.data(), raw.size() * sizeof(float));
          if (r.terminated || r.truncated) break;
        }
        std::printf("%s opts %d seed %llu: %d steps, return %.17g, success %d, hash %016llx\n", task_name(o.task), opts,
                    (unsigned long long)seed, steps, ret, (int)env.success(), (unsigned long long)h);
        ++variant;
      }
    }
  std::printf("spec:");
  for (int t = 0; t < 3; ++t) {
    const auto s = task_spec(static_cast<Task>(t));
    std::printf(" %s %d %.17g %.17g;", task_name(static_cast<Task>(t)), s.time_limit, s.discount, s.success_threshold);
  }
  std::printf(" parse drawer=%d\n", (int)parse_task("drawer"));
  return 0;
}
