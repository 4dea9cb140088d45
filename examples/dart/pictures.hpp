#pragma once
// Files for people to look at: a point cloud as an ASCII PLY (Open3D, MeshLab, CloudCompare open it), a cloud
// rendered to a PNG picture (an oblique view, points splatted with a depth buffer), and a learning curve as SVG
// from the trainer's eval.csv. PNG through libpng (Debian libpng-dev, which DART's own dependencies bring).
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>
#include <string>
#include <vector>

#include <png.h>

#include "pprl/core/error.hpp"
#include "pprl/rl/logs.hpp"

namespace pprl::dart_env {

/// Writes n points of 6 floats (xyz, rgb in [0, 1]) as an ASCII PLY file.
inline void write_ply(const std::filesystem::path& path, const float* points, std::size_t n) {
  std::ofstream f(path);
  require<IoError>(f.good(), "write_ply: cannot write ", path.string());
  f << "ply\nformat ascii 1.0\nelement vertex " << n
    << "\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
       "property uchar blue\nend_header\n";
  for (std::size_t i = 0; i < n; ++i) {
    const float* p = points + 6 * i;
    auto byte = [](float c) { return static_cast<int>(std::lround(std::clamp(c, 0.0f, 1.0f) * 255.0f)); };
    f << p[0] << ' ' << p[1] << ' ' << p[2] << ' ' << byte(p[3]) << ' ' << byte(p[4]) << ' ' << byte(p[5]) << '\n';
  }
  require<IoError>(f.good(), "write_ply: writing ", path.string(), " failed");
}

/// Writes an 8-bit RGB image (row-major, 3 bytes per pixel) as a PNG file, through libpng.
inline void write_png(const std::filesystem::path& path, int width, int height, const std::vector<unsigned char>& rgb) {
  require(width > 0 && height > 0 && rgb.size() == static_cast<std::size_t>(width) * height * 3,
          "write_png: expected ", width, " x ", height, " x 3 bytes, got ", rgb.size());
  png_image image{};
  image.version = PNG_IMAGE_VERSION;
  image.width = static_cast<png_uint_32>(width);
  image.height = static_cast<png_uint_32>(height);
  image.format = PNG_FORMAT_RGB;
  if (!png_image_write_to_file(&image, path.c_str(), 0, rgb.data(), 0, nullptr))
    throw IoError(pprl::detail::cat("write_png: cannot write ", path.string(), ": ", image.message));
}

/// Renders n points (6 floats each) seen obliquely (azimuth and elevation in radians) onto a size x size
/// picture with a white background; the view fits the cloud's bounding sphere.
inline std::vector<unsigned char> render_cloud(const float* points, std::size_t n, int size, double azimuth = 0.6,
                                               double elevation = 0.5) {
  std::vector<unsigned char> img(static_cast<std::size_t>(size) * size * 3, 255);
  if (n == 0) return img;
  double c[3] = {0, 0, 0};
  for (std::size_t i = 0; i < n; ++i)
    for (int k = 0; k < 3; ++k) c[k] += points[6 * i + k] / static_cast<double>(n);
  double radius = 1e-9;
  for (std::size_t i = 0; i < n; ++i) {
    double d2 = 0;
    for (int k = 0; k < 3; ++k) d2 += (points[6 * i + k] - c[k]) * (points[6 * i + k] - c[k]);
    radius = std::max(radius, std::sqrt(d2));
  }
  // view axes: right, up and toward the viewer, for z up in the cloud's frame
  const double ca = std::cos(azimuth), sa = std::sin(azimuth), ce = std::cos(elevation), se = std::sin(elevation);
  const double right[3] = {-sa, ca, 0}, up[3] = {-ca * se, -sa * se, ce}, toward[3] = {ca * ce, sa * ce, se};
  std::vector<double> depth(static_cast<std::size_t>(size) * size, -std::numeric_limits<double>::infinity());
  const int splat = std::max(1, size / 160);
  for (std::size_t i = 0; i < n; ++i) {
    const float* p = points + 6 * i;
    double x = 0, y = 0, z = 0;
    for (int k = 0; k < 3; ++k) {
      x += (p[k] - c[k]) * right[k];
      y += (p[k] - c[k]) * up[k];
      z += (p[k] - c[k]) * toward[k];
    }
    const int u = static_cast<int>((0.5 + 0.45 * x / radius) * size), v = static_cast<int>((0.5 - 0.45 * y / radius) * size);
    for (int dv = -splat; dv <= splat; ++dv)
      for (int du = -splat; du <= splat; ++du) {
        const int uu = u + du, vv = v + dv;
        if (uu < 0 || vv < 0 || uu >= size || vv >= size) continue;
        const std::size_t px = static_cast<std::size_t>(vv) * size + static_cast<std::size_t>(uu);
        if (z <= depth[px]) continue;
        depth[px] = z;
        for (int k = 0; k < 3; ++k)
          img[3 * px + static_cast<std::size_t>(k)] =
              static_cast<unsigned char>(std::lround(std::clamp(p[3 + k], 0.0f, 1.0f) * 255.0f));
      }
  }
  return img;
}

namespace detail {
/// Axis ticks at 1, 2 or 5 times a power of ten covering [lo, hi], about `want` of them, each label written with
/// as many decimals as the step needs, so that no two labels read the same.
struct Ticks {
  std::vector<double> values;
  int decimals = 0;
  double lo = 0, hi = 1;  // the axis range: the outer ticks
  std::string label(double v) const {
    std::ostringstream o;
    o.setf(std::ios::fixed);
    o.precision(decimals);
    o << (std::abs(v) < 1e-12 ? 0.0 : v);
    return o.str();
  }
};
inline Ticks nice_ticks(double lo, double hi, int want = 5) {
  if (!(hi > lo)) {
    const double pad = std::max(1e-3, 0.05 * std::abs(lo));
    lo -= pad;
    hi += pad;
  }
  const double raw = (hi - lo) / std::max(1, want - 1);
  const double mag = std::pow(10.0, std::floor(std::log10(raw)));
  double step = 10 * mag;
  for (double m : {1.0, 2.0, 5.0, 10.0})
    if (m * mag >= raw) {
      step = m * mag;
      break;
    }
  Ticks t;
  t.lo = std::floor(lo / step + 1e-9) * step;
  t.hi = std::ceil(hi / step - 1e-9) * step;
  for (double v = t.lo; v <= t.hi + 0.5 * step; v += step) t.values.push_back(v);
  t.decimals = std::max(0, static_cast<int>(-std::floor(std::log10(step) + 1e-9)));
  return t;
}
}  // namespace detail

/// Writes the learning curve of a run as SVG: from the trainer's eval.csv, the evaluation success rate (left axis)
/// with its per-evaluation 95 % interval as a band, and the evaluation mean return (right axis) with its band;
/// from losses.csv (if given and present), the mean return of the recent training episodes beside them. Returns
/// false when eval.csv has no rows.
inline bool write_learning_curve(const std::filesystem::path& eval_csv, const std::filesystem::path& svg,
                                 const std::string& title, const std::filesystem::path& loss_csv = {}) {
  // the columns by name from the trainer's own table of them (pprl/rl/logs.hpp)
  if (!std::filesystem::exists(eval_csv)) return false;
  const auto ev = rl::read_csv_columns<rl::EvalRow>(eval_csv, {"env_steps", "mean_return", "return_ci_low", "return_ci_high",
                                                               "success_rate", "success_ci_low", "success_ci_high"});
  const auto& steps = ev[0];
  if (steps.empty()) return false;
  std::vector<std::vector<double>> tr(2);
  if (!loss_csv.empty() && std::filesystem::exists(loss_csv))
    tr = rl::read_csv_columns<rl::LossRow>(loss_csv, {"env_steps", "recent_return"});
  const double w = 760, h = 440, l = 70, r = 70, t = 40, b = 100;
  double xmax = 1;
  for (double s : steps) xmax = std::max(xmax, s);
  for (double s : tr[0]) xmax = std::max(xmax, s);
  double rmin = std::numeric_limits<double>::infinity(), rmax = -rmin;
  auto widen = [&](const std::vector<double>& v) {
    for (double x : v)
      if (std::isfinite(x)) rmin = std::min(rmin, x), rmax = std::max(rmax, x);
  };
  widen(ev[1]);
  widen(ev[2]);
  widen(ev[3]);
  widen(tr[1]);
  if (!std::isfinite(rmin)) rmin = -1, rmax = 0;
  const auto xt = detail::nice_ticks(0, xmax, 6), rt = detail::nice_ticks(rmin, rmax, 6);
  auto X = [&](double s) { return l + (w - l - r) * (s - xt.lo) / (xt.hi - xt.lo); };
  auto Ys = [&](double s) { return h - b - (h - t - b) * s; };
  auto Yr = [&](double v) { return h - b - (h - t - b) * (v - rt.lo) / (rt.hi - rt.lo); };
  std::ofstream f(svg);
  require<IoError>(f.good(), "write_learning_curve: cannot write ", svg.string());
  f << "<svg xmlns='http://www.w3.org/2000/svg' width='" << w << "' height='" << h << "' font-family='sans-serif' "
    << "font-size='12'>\n<rect width='100%' height='100%' fill='white'/>\n<text x='" << w / 2 << "' y='20' "
    << "text-anchor='middle' font-size='14'>" << title << "</text>\n";
  f << "<line x1='" << l << "' y1='" << h - b << "' x2='" << w - r << "' y2='" << h - b << "' stroke='black'/>\n";
  f << "<line x1='" << l << "' y1='" << t << "' x2='" << l << "' y2='" << h - b << "' stroke='#1f77b4'/>\n";
  f << "<line x1='" << w - r << "' y1='" << t << "' x2='" << w - r << "' y2='" << h - b << "' stroke='#d62728'/>\n";
  for (int i = 0; i <= 4; ++i) {
    const double s = i / 4.0;
    f << "<line x1='" << l << "' y1='" << Ys(s) << "' x2='" << w - r << "' y2='" << Ys(s)
      << "' stroke='#eeeeee'/>\n";
    f << "<text x='" << l - 6 << "' y='" << Ys(s) + 4 << "' text-anchor='end' fill='#1f77b4'>" << 100 * s
      << "%</text>\n";
  }
  for (double v : rt.values)
    f << "<text x='" << w - r + 6 << "' y='" << Yr(v) + 4 << "' fill='#d62728'>" << rt.label(v) << "</text>\n";
  for (double v : xt.values)
    f << "<text x='" << X(v) << "' y='" << h - b + 18 << "' text-anchor='middle'>" << xt.label(v) << "</text>\n";
  f << "<text x='" << w / 2 << "' y='" << h - b + 36 << "' text-anchor='middle'>environment steps</text>\n";
  f << "<text transform='translate(16," << (t + h - b) / 2 << ") rotate(-90)' text-anchor='middle' fill='#1f77b4'>"
    << "evaluation success rate</text>\n";
  f << "<text transform='translate(" << w - 12 << "," << (t + h - b) / 2 << ") rotate(90)' text-anchor='middle' "
    << "fill='#d62728'>mean return</text>\n";
  // a band between two series (skipping points where either is missing), then the line of the middle one
  auto band = [&](const std::vector<double>& xs, const std::vector<double>& lo, const std::vector<double>& hi, auto Y,
                  const char* colour) {
    std::ostringstream up, down;
    int n = 0;
    for (std::size_t i = 0; i < xs.size(); ++i)
      if (std::isfinite(lo[i]) && std::isfinite(hi[i])) up << X(xs[i]) << ',' << Y(hi[i]) << ' ', ++n;
    for (std::size_t i = xs.size(); i-- > 0;)
      if (std::isfinite(lo[i]) && std::isfinite(hi[i])) down << X(xs[i]) << ',' << Y(lo[i]) << ' ';
    if (n >= 2)
      f << "<polygon fill='" << colour << "' fill-opacity='0.15' stroke='none' points='" << up.str() << down.str()
        << "'/>\n";
  };
  auto line = [&](const std::vector<double>& xs, const std::vector<double>& ys, auto Y, const char* colour,
                  const char* extra) {
    f << "<polyline fill='none' stroke='" << colour << "' stroke-width='2' " << extra << " points='";
    for (std::size_t i = 0; i < xs.size(); ++i)
      if (std::isfinite(ys[i])) f << X(xs[i]) << ',' << Y(ys[i]) << ' ';
    f << "'/>\n";
    for (std::size_t i = 0; i < xs.size(); ++i)
      if (std::isfinite(ys[i]) && xs.size() <= 60)
        f << "<circle cx='" << X(xs[i]) << "' cy='" << Y(ys[i]) << "' r='2.5' fill='" << colour << "'/>\n";
  };
  band(steps, ev[5], ev[6], Ys, "#1f77b4");
  band(steps, ev[2], ev[3], Yr, "#d62728");
  if (!tr[0].empty()) {
    f << "<polyline fill='none' stroke='#ff9896' stroke-width='1.5' stroke-dasharray='4,3' points='";
    for (std::size_t i = 0; i < tr[0].size(); ++i)
      if (std::isfinite(tr[1][i])) f << X(tr[0][i]) << ',' << Yr(tr[1][i]) << ' ';
    f << "'/>\n";
  }
  line(steps, ev[4], Ys, "#1f77b4", "");
  line(steps, ev[1], Yr, "#d62728", "");
  // the legend in a row under the plot, where no curve can hide it
  f << "<text x='" << l << "' y='" << h - 30 << "' font-size='11' fill='#1f77b4'>evaluation success rate "
    << "(band: 95 % Wilson)</text>\n";
  f << "<text x='" << w / 2 << "' y='" << h - 30 << "' font-size='11' fill='#d62728'>evaluation mean return "
    << "(band: 95 % bootstrap)</text>\n";
  if (!tr[0].empty())
    f << "<text x='" << w / 2 << "' y='" << h - 12 << "' font-size='11' fill='#ff9896'>training episodes' mean "
      << "return (last 20, dashed)</text>\n";
  f << "</svg>\n";
  return true;
}

}  // namespace pprl::dart_env
