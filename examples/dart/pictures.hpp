#pragma once
// Files for people to look at: a point cloud as an ASCII PLY (Open3D, MeshLab, CloudCompare open it), a cloud
// rendered to a PNG picture (an oblique view, points splatted with a depth buffer), and a learning curve as SVG
// from the trainer's eval.csv. PNG is written uncompressed (stored deflate blocks), so no zlib is needed.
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

#include "pprl/core/error.hpp"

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

namespace detail {
inline std::uint32_t crc32(const unsigned char* data, std::size_t n, std::uint32_t crc = 0) {
  static const auto table = [] {
    std::array<std::uint32_t, 256> t{};
    for (std::uint32_t i = 0; i < 256; ++i) {
      std::uint32_t c = i;
      for (int k = 0; k < 8; ++k) c = (c & 1) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
      t[i] = c;
    }
    return t;
  }();
  crc = ~crc;
  for (std::size_t i = 0; i < n; ++i) crc = table[(crc ^ data[i]) & 0xFF] ^ (crc >> 8);
  return ~crc;
}
inline void put32(std::vector<unsigned char>& v, std::uint32_t x) {
  for (int s = 24; s >= 0; s -= 8) v.push_back(static_cast<unsigned char>(x >> s));
}
inline void png_chunk(std::ofstream& f, const char* type, const std::vector<unsigned char>& data) {
  std::vector<unsigned char> c;
  put32(c, static_cast<std::uint32_t>(data.size()));
  c.insert(c.end(), type, type + 4);
  c.insert(c.end(), data.begin(), data.end());
  std::vector<unsigned char> crc;
  put32(crc, crc32(c.data() + 4, c.size() - 4));
  c.insert(c.end(), crc.begin(), crc.end());
  f.write(reinterpret_cast<const char*>(c.data()), static_cast<std::streamsize>(c.size()));
}
}  // namespace detail

/// Writes an 8-bit RGB image (row-major, 3 bytes per pixel) as a PNG file.
inline void write_png(const std::filesystem::path& path, int width, int height, const std::vector<unsigned char>& rgb) {
  require(width > 0 && height > 0 && rgb.size() == static_cast<std::size_t>(width) * height * 3,
          "write_png: expected ", width, " x ", height, " x 3 bytes, got ", rgb.size());
  std::ofstream f(path, std::ios::binary);
  require<IoError>(f.good(), "write_png: cannot write ", path.string());
  const unsigned char sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
  f.write(reinterpret_cast<const char*>(sig), 8);
  std::vector<unsigned char> ihdr;
  detail::put32(ihdr, static_cast<std::uint32_t>(width));
  detail::put32(ihdr, static_cast<std::uint32_t>(height));
  ihdr.insert(ihdr.end(), {8, 2, 0, 0, 0});  // 8 bits, RGB, deflate, no filter method, no interlace
  detail::png_chunk(f, "IHDR", ihdr);
  // the raw scanlines (filter byte 0 each) in stored deflate blocks, zlib-wrapped with an Adler-32
  std::vector<unsigned char> raw;
  const std::size_t row = static_cast<std::size_t>(width) * 3;
  for (int y = 0; y < height; ++y) {
    raw.push_back(0);
    raw.insert(raw.end(), rgb.begin() + static_cast<std::ptrdiff_t>(y * row),
               rgb.begin() + static_cast<std::ptrdiff_t>((y + 1) * row));
  }
  std::vector<unsigned char> z{0x78, 0x01};
  for (std::size_t pos = 0; pos < raw.size() || pos == 0;) {
    const std::size_t len = std::min<std::size_t>(65535, raw.size() - pos);
    const bool last = pos + len >= raw.size();
    z.push_back(last ? 1 : 0);
    z.push_back(static_cast<unsigned char>(len & 0xFF));
    z.push_back(static_cast<unsigned char>(len >> 8));
    z.push_back(static_cast<unsigned char>(~len & 0xFF));
    z.push_back(static_cast<unsigned char>((~len >> 8) & 0xFF));
    z.insert(z.end(), raw.begin() + static_cast<std::ptrdiff_t>(pos),
             raw.begin() + static_cast<std::ptrdiff_t>(pos + len));
    pos += len;
    if (last) break;
  }
  std::uint32_t a = 1, b = 0;
  for (unsigned char c : raw) {
    a = (a + c) % 65521;
    b = (b + a) % 65521;
  }
  detail::put32(z, (b << 16) | a);
  detail::png_chunk(f, "IDAT", z);
  detail::png_chunk(f, "IEND", {});
  require<IoError>(f.good(), "write_png: writing ", path.string(), " failed");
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

/// Plots the success rate and the mean return of eval.csv (the trainer's evaluation log) against environment
/// steps as an SVG. Returns false when the file has no evaluation rows yet.
inline bool write_learning_curve(const std::filesystem::path& eval_csv, const std::filesystem::path& svg,
                                 const std::string& title) {
  std::ifstream in(eval_csv);
  if (!in.good()) return false;
  std::string line;
  std::getline(in, line);  // header
  std::vector<double> steps, ret, succ;
  while (std::getline(in, line)) {
    std::vector<double> v;
    std::stringstream ss(line);
    std::string cell;
    while (std::getline(ss, cell, ',')) v.push_back(std::atof(cell.c_str()));
    if (v.size() < 7) continue;
    steps.push_back(v[0]);
    ret.push_back(v[3]);
    succ.push_back(v[6]);
  }
  if (steps.empty()) return false;
  const double w = 640, h = 360, l = 60, r = 60, t = 40, b = 50;
  const double xmax = std::max(1.0, *std::max_element(steps.begin(), steps.end()));
  double rmin = *std::min_element(ret.begin(), ret.end()), rmax = *std::max_element(ret.begin(), ret.end());
  if (rmax - rmin < 1e-9) rmin -= 1, rmax += 1;
  auto X = [&](double s) { return l + (w - l - r) * s / xmax; };
  auto Ys = [&](double s) { return h - b - (h - t - b) * s; };
  auto Yr = [&](double v) { return h - b - (h - t - b) * (v - rmin) / (rmax - rmin); };
  std::ofstream f(svg);
  require<IoError>(f.good(), "write_learning_curve: cannot write ", svg.string());
  f << "<svg xmlns='http://www.w3.org/2000/svg' width='" << w << "' height='" << h << "' font-family='sans-serif' "
    << "font-size='12'>\n<rect width='100%' height='100%' fill='white'/>\n<text x='" << w / 2 << "' y='20' "
    << "text-anchor='middle' font-size='14'>" << title << "</text>\n";
  f << "<line x1='" << l << "' y1='" << h - b << "' x2='" << w - r << "' y2='" << h - b << "' stroke='black'/>\n";
  f << "<line x1='" << l << "' y1='" << t << "' x2='" << l << "' y2='" << h - b << "' stroke='black'/>\n";
  f << "<line x1='" << w - r << "' y1='" << t << "' x2='" << w - r << "' y2='" << h - b << "' stroke='black'/>\n";
  for (int i = 0; i <= 4; ++i) {
    const double s = i / 4.0;
    f << "<text x='" << l - 6 << "' y='" << Ys(s) + 4 << "' text-anchor='end' fill='#1f77b4'>" << 100 * s
      << "%</text>\n";
    f << "<text x='" << w - r + 6 << "' y='" << Ys(s) + 4 << "' fill='#d62728'>" << std::lround(rmin + s * (rmax - rmin))
      << "</text>\n";
    f << "<text x='" << X(s * xmax) << "' y='" << h - b + 18 << "' text-anchor='middle'>" << std::lround(s * xmax)
      << "</text>\n";
  }
  f << "<text x='" << w / 2 << "' y='" << h - 10 << "' text-anchor='middle'>environment steps</text>\n";
  auto poly = [&](const std::vector<double>& ys, auto Y, const char* colour) {
    f << "<polyline fill='none' stroke='" << colour << "' stroke-width='2' points='";
    for (std::size_t i = 0; i < steps.size(); ++i) f << X(steps[i]) << ',' << Y(ys[i]) << ' ';
    f << "'/>\n";
  };
  poly(succ, Ys, "#1f77b4");
  poly(ret, Yr, "#d62728");
  f << "<text x='" << l + 10 << "' y='" << t + 14 << "' fill='#1f77b4'>success rate</text>\n";
  f << "<text x='" << l + 10 << "' y='" << t + 30 << "' fill='#d62728'>mean return</text>\n</svg>\n";
  return true;
}

}  // namespace pprl::dart_env
