#pragma once
// Pendulum-v1 with Gymnasium's dynamics exactly (g 10, m 1, l 1, dt 0.05, max speed 8, max torque 2,
// reward -(angle_normalize(theta)^2 + 0.1 thetadot^2 + 0.001 u^2), 200 steps then truncation, initial theta
// uniform in [-pi, pi] and thetadot in [-1, 1]; theta = 0 is upright), and a variant seen only as a 3-D point
// cloud: points on the rod and on the bob's sphere, xyz+rgb, in a camera frame jittered per episode, plus the
// angular velocity as the only state. The action is in [-1, 1] and scaled to the torque range.
#include <algorithm>
#include <array>
#include <cmath>
#include <numbers>
#include <span>
#include <vector>

#include "pprl/core/random.hpp"
#include "pprl/rl/environment.hpp"

namespace pprl::rl {

/// The pendulum's physics and reward, shared by both observation variants.
struct PendulumDynamics {
  static constexpr double g = 10.0, m = 1.0, l = 1.0, dt = 0.05, max_speed = 8.0, max_torque = 2.0;
  static constexpr int max_steps = 200;
  double theta = 0.0, theta_dot = 0.0;
  int steps = 0;

  /// ((x + pi) mod 2 pi) - pi with a non-negative modulo, as Python's %.
  static double angle_normalize(double x) {
    double r = std::fmod(x + std::numbers::pi, 2.0 * std::numbers::pi);
    if (r < 0) r += 2.0 * std::numbers::pi;
    return r - std::numbers::pi;
  }
  void reset(Rng& rng) {
    theta = rng.uniform(-std::numbers::pi, std::numbers::pi);
    theta_dot = rng.uniform(-1.0, 1.0);
    steps = 0;
  }
  /// Applies the torque (action in [-1, 1] scaled by max_torque, clipped as Gymnasium) and returns the reward.
  double step(double action) {
    const double u = std::clamp(action * max_torque, -max_torque, max_torque);
    const double cost = std::pow(angle_normalize(theta), 2) + 0.1 * theta_dot * theta_dot + 0.001 * u * u;
    double new_dot = theta_dot + (3.0 * g / (2.0 * l) * std::sin(theta) + 3.0 / (m * l * l) * u) * dt;
    new_dot = std::clamp(new_dot, -max_speed, max_speed);
    theta = theta + new_dot * dt;
    theta_dot = new_dot;
    ++steps;
    return -cost;
  }
  bool truncated() const { return steps >= max_steps; }

  /// The saved dynamics: angle, angular velocity and the step count within the episode.
  static constexpr std::int64_t max_saved_steps = 1000000000;
  struct State {
    double theta = 0.0, theta_dot = 0.0;
    std::int64_t steps = 0;
    void write(const StateWriter& w) const {
      w.real("theta", theta);
      w.real("theta_dot", theta_dot);
      w.integer("steps", steps);
    }
    bool operator==(const State&) const = default;
    static State read(const StateReader& r) {
      return {r.real("theta"), r.real("theta_dot"), r.integer("steps", 0, max_saved_steps)};
    }
    /// Refuses (IoError, naming `who`) a state that read() would have refused.
    void check(const char* who) const {
      require<IoError>(std::isfinite(theta) && std::isfinite(theta_dot), who,
                       ": the angle or angular velocity is not finite");
      require<IoError>(steps >= 0 && steps <= max_saved_steps, who, ": the step count ", steps, " is outside [0, ",
                       max_saved_steps, "]");
    }
  };
  State save() const { return {theta, theta_dot, steps}; }
  void load(const State& s) {
    theta = s.theta;
    theta_dot = s.theta_dot;
    steps = static_cast<int>(s.steps);
  }
  /// Refuses a generator state Rng::set_state would refuse, as an IoError naming `who`.
  static void check_rng(const Rng::State& rng, const char* who) {
    const char* why = rng.invalid_because();
    require<IoError>(why == nullptr, who, ": the generator state is not valid: ", why ? why : "");
  }
};

/// Pendulum-v1: observation [cos theta, sin theta, theta_dot].
class Pendulum {
 public:
  using Obs = Observation<0, 3>;
  static constexpr int action_dim = 1;

  Obs reset(std::uint64_t seed) {
    rng_.reseed(seed);
    dyn_.reset(rng_);
    return observe();
  }
  StepResult<Obs> step(std::span<const float> action) {
    require<ShapeError>(action.size() == 1, "Pendulum::step: expected 1 action value, got ", action.size());
    const double r = dyn_.step(action[0]);
    return {observe(), r, false, dyn_.truncated(), false};
  }
  const PendulumDynamics& dynamics() const { return dyn_; }
  PendulumDynamics& dynamics() { return dyn_; }

  /// The saved episode: the dynamics and the generator.
  struct State {
    PendulumDynamics::State dynamics;
    Rng::State rng;
    void write(const StateWriter& w) const {
      dynamics.write(w);
      w.rng("rng", rng);
    }
    static State read(const StateReader& r) { return {PendulumDynamics::State::read(r), r.rng("rng")}; }
    bool operator==(const State&) const = default;
  };
  State save_state() const { return {dyn_.save(), rng_.state()}; }
  void load_state(const State& s) {
    s.dynamics.check("Pendulum::load_state");
    PendulumDynamics::check_rng(s.rng, "Pendulum::load_state");
    dyn_.load(s.dynamics);
    rng_.set_state(s.rng);
  }

 private:
  Obs observe() const {
    Obs o;
    o.state = {static_cast<float>(std::cos(dyn_.theta)), static_cast<float>(std::sin(dyn_.theta)),
               static_cast<float>(dyn_.theta_dot)};
    return o;
  }
  PendulumDynamics dyn_;
  Rng rng_{0};
};

/// The pendulum seen as a point cloud: rod points (grey) from the pivot to the bob, and points on the bob's
/// sphere (red), min_points..max_points in all (a new count every frame, so batches are ragged), seen by a
/// camera whose pose is jittered per episode (translation uniform in +-jitter m on each axis, rotation uniform in
/// +-jitter_angle rad about each axis). The state is the angular velocity / max_speed. The pendulum swings in the
/// x-y plane of the world (y up); the camera looks along -z.
class PointCloudPendulum {
 public:
  using Obs = Observation<6, 1>;
  static constexpr int action_dim = 1;

  struct Options {
    int min_points = 40, max_points = 56;
    double bob_radius = 0.15;
    double jitter = 0.05, jitter_angle = 0.05;
  };
  PointCloudPendulum() = default;
  explicit PointCloudPendulum(Options o) : opt_(o) {
    require(o.min_points >= 8 && o.max_points >= o.min_points, "PointCloudPendulum: bad point counts ",
            o.min_points, "..", o.max_points);
  }

  Obs reset(std::uint64_t seed) {
    rng_.reseed(seed);
    dyn_.reset(rng_);
    for (auto& t : offset_) t = rng_.uniform(-opt_.jitter, opt_.jitter);
    const double ax = rng_.uniform(-opt_.jitter_angle, opt_.jitter_angle);
    const double ay = rng_.uniform(-opt_.jitter_angle, opt_.jitter_angle);
    const double az = rng_.uniform(-opt_.jitter_angle, opt_.jitter_angle);
    set_rotation(ax, ay, az);
    return observe();
  }
  StepResult<Obs> step(std::span<const float> action) {
    require<ShapeError>(action.size() == 1, "PointCloudPendulum::step: expected 1 action value, got ", action.size());
    const double r = dyn_.step(action[0]);
    return {observe(), r, false, dyn_.truncated(), false};
  }
  const PendulumDynamics& dynamics() const { return dyn_; }

  /// The saved episode: the dynamics, the camera's pose (offset, row-major rotation) and the generator.
  struct State {
    PendulumDynamics::State dynamics;
    std::array<double, 3> camera_offset{};
    std::array<double, 9> camera_rotation{};
    Rng::State rng;
    void write(const StateWriter& w) const {
      dynamics.write(w);
      w.reals("camera_offset", camera_offset);
      w.reals("camera_rotation", camera_rotation);
      w.rng("rng", rng);
    }
    static State read(const StateReader& r) {
      State s{PendulumDynamics::State::read(r), {}, {}, r.rng("rng")};
      const auto t = r.reals("camera_offset", 3), q = r.reals("camera_rotation", 9);
      std::copy(t.begin(), t.end(), s.camera_offset.begin());
      std::copy(q.begin(), q.end(), s.camera_rotation.begin());
      return s;
    }
    bool operator==(const State&) const = default;
  };
  State save_state() const { return {dyn_.save(), offset_, rot_, rng_.state()}; }
  void load_state(const State& s) {
    s.dynamics.check("PointCloudPendulum::load_state");
    PendulumDynamics::check_rng(s.rng, "PointCloudPendulum::load_state");
    for (double v : s.camera_offset)
      require<IoError>(std::isfinite(v), "PointCloudPendulum::load_state: the camera's offset is not finite");
    for (double v : s.camera_rotation)
      require<IoError>(std::isfinite(v), "PointCloudPendulum::load_state: the camera's rotation is not finite");
    dyn_.load(s.dynamics);
    offset_ = s.camera_offset;
    rot_ = s.camera_rotation;
    rng_.set_state(s.rng);
  }

 private:
  void set_rotation(double ax, double ay, double az) {
    const double cx = std::cos(ax), sx = std::sin(ax), cy = std::cos(ay), sy = std::sin(ay), cz = std::cos(az),
                 sz = std::sin(az);
    // R = Rz * Ry * Rx, row-major
    rot_ = {cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx,
            sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx,
            -sy,     cy * sx,                cy * cx};
  }
  void add_point(Obs& o, double x, double y, double z, float r, float g, float b) {
    const double p[3] = {x, y, z};
    float q[6];
    for (int i = 0; i < 3; ++i)
      q[i] = static_cast<float>(rot_[3 * i] * p[0] + rot_[3 * i + 1] * p[1] + rot_[3 * i + 2] * p[2] + offset_[i]);
    q[3] = r;
    q[4] = g;
    q[5] = b;
    o.cloud.push_back(q);
  }
  Obs observe() {
    Obs o;
    const int n = opt_.min_points + static_cast<int>(rng_.below(static_cast<std::uint64_t>(opt_.max_points - opt_.min_points + 1)));
    const int n_bob = n / 2, n_rod = n - n_bob;
    const double bx = PendulumDynamics::l * std::sin(dyn_.theta), by = PendulumDynamics::l * std::cos(dyn_.theta);
    o.cloud.reserve(n);
    const float grey = 128.0f / 255.0f, red = 1.0f, dark = 32.0f / 255.0f;
    for (int i = 0; i < n_rod; ++i) {  // the rod: a thin line from the pivot to the bob, a little thickness
      const double t = rng_.uniform();
      add_point(o, t * bx + rng_.uniform(-0.01, 0.01), t * by + rng_.uniform(-0.01, 0.01), rng_.uniform(-0.01, 0.01),
                grey, grey, grey);
    }
    for (int i = 0; i < n_bob; ++i) {  // the bob: uniform on its sphere (normalised Gaussian direction)
      double d[3] = {rng_.normal(), rng_.normal(), rng_.normal()};
      const double norm = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) + 1e-12;
      add_point(o, bx + opt_.bob_radius * d[0] / norm, by + opt_.bob_radius * d[1] / norm,
                opt_.bob_radius * d[2] / norm, red, dark, dark);
    }
    o.state = {static_cast<float>(dyn_.theta_dot / PendulumDynamics::max_speed)};
    return o;
  }

  Options opt_{};
  PendulumDynamics dyn_;
  Rng rng_{0};
  std::array<double, 3> offset_{};
  std::array<double, 9> rot_{1, 0, 0, 0, 1, 0, 0, 0, 1};
};

}  // namespace pprl::rl
