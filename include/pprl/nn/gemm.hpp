#pragma once
// Matrix products of the layers: C (row-major) = A B or C += A B, with A and B given by pointer and strides
// (so transposed operands need no copy). Every layer's product goes through gemm<T>() below, which takes three
// process-wide settings (read once from the environment, then set by the program):
//
// - The backend. `builtin` (the default, header-only): for float on AVX-512 a BLIS-style kernel. A and B are
//   packed into cache blocks (KC x MC of A in panels of MR = 14 rows, KC x NC of B in panels of NR = 32
//   columns) and a 14 x 32 register-blocked micro-kernel (28 accumulators, one broadcast and two loads per k)
//   does the FMAs. C is cut into one region per thread (rows or columns, whichever keeps the regions squarer),
//   each region computed independently. Thin products and everything else (every product, without AVX-512) go
//   through Eigen's blocked GEMM, C cut by bands of rows or columns among the threads at Eigen's register tiles
//   (the same bits as on one thread), or through its matrix-vector kernels. `onednn` (only when
//   compiled with PPRL_HAVE_ONEDNN, CMake option PPRL_WITH_ONEDNN): oneDNN's sgemm and bf16 matmul, the library
//   PyTorch uses on CPU (pprl/nn/gemm_onednn.hpp).
// - The blocking (MC, KC, NC): chosen at run time from the CPU's cache sizes (gemm_blocking_for), in the way of
//   BLIS's analytical model: an MC x KC block of A in 1/3 of L2, and a KC x NR panel of B of 4/3 of L1 (longer
//   than BLIS's, see gemm_blocking_for). K is cut into equal passes of at most KC.
// - The matmul precision (set_matmul_precision, PyTorch's torch.set_float32_matmul_precision): `fp32`, or
//   `bf16`: float operands rounded to bfloat16 (round to nearest even) as they are packed, products accumulated
//   in float. Everything outside the products (master weights, optimiser, norms, softmax, losses) stays float.
//   Built-in: AVX512-BF16 dot products (vdpbf16ps) when compiled for them, else the same rounding with float
//   FMAs (same numbers, no speed-up); without AVX-512, and for thin products, bf16 computes in float. oneDNN:
//   its bf16 matmul, which uses AMX tiles where the CPU and the OS allow (pprl::cpu::request_amx asks Linux for
//   the permission first) and AVX512-BF16 otherwise.
//
// All are checked against a plain triple loop in tests/test_gemm.cpp.
#include <Eigen/Core>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <memory>
#include <new>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#if defined(__AVX512F__)
#include <immintrin.h>
#endif
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
#include <omp.h>
#endif

#include "pprl/core/cpu.hpp"
#include "pprl/nn/tensor.hpp"

namespace pprl::nn {

/// A strided matrix operand: element (i, j) is data[i * row_stride + j * col_stride].
template <class T>
struct Operand {
  const T* data;
  Eigen::Index row_stride, col_stride;
  T operator()(Eigen::Index i, Eigen::Index j) const { return data[i * row_stride + j * col_stride]; }
};

/// Plain triple-loop reference: C[M,N] (row stride ldc) = (accumulate ? C : 0) + A[M,K] B[K,N].
template <class T>
void gemm_reference(Eigen::Index M, Eigen::Index N, Eigen::Index K, Operand<T> A, Operand<T> B, T* C, Eigen::Index ldc,
                    bool accumulate) {
  for (Eigen::Index i = 0; i < M; ++i)
    for (Eigen::Index j = 0; j < N; ++j) {
      double s = accumulate ? static_cast<double>(C[i * ldc + j]) : 0.0;
      for (Eigen::Index k = 0; k < K; ++k) s += static_cast<double>(A(i, k)) * static_cast<double>(B(k, j));
      C[i * ldc + j] = static_cast<T>(s);
    }
}

/// float rounded to the nearest bfloat16 (ties to even), as the 16 high bits of a float; NaN stays NaN.
inline std::uint16_t to_bf16_bits(float x) {
  std::uint32_t u;
  std::memcpy(&u, &x, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) return static_cast<std::uint16_t>((u >> 16) | 0x40u);  // quiet NaN
  u += 0x7fffu + ((u >> 16) & 1u);
  return static_cast<std::uint16_t>(u >> 16);
}
/// float rounded to bfloat16 precision, as a float.
inline float round_to_bf16(float x) {
  const std::uint32_t u = static_cast<std::uint32_t>(to_bf16_bits(x)) << 16;
  float y;
  std::memcpy(&y, &u, 4);
  return y;
}

/// Which code computes the products.
enum class GemmBackend { builtin, onednn };
/// Operand precision of the float products: fp32 (PyTorch parity) or bf16 operands with float accumulation.
enum class MatmulPrecision { fp32, bf16 };

inline const char* to_string(GemmBackend b) { return b == GemmBackend::builtin ? "builtin" : "onednn"; }
inline const char* to_string(MatmulPrecision p) { return p == MatmulPrecision::fp32 ? "fp32" : "bf16"; }
/// "fp32" or "bf16" (a program's --precision option); anything else throws std::invalid_argument.
inline MatmulPrecision parse_matmul_precision(const std::string& s) {
  if (s == "fp32") return MatmulPrecision::fp32;
  if (s == "bf16") return MatmulPrecision::bf16;
  throw std::invalid_argument("matmul precision must be fp32 or bf16, got '" + s + "'");
}

/// Whether this build can use oneDNN (compiled with PPRL_HAVE_ONEDNN).
constexpr bool have_onednn() {
#if defined(PPRL_HAVE_ONEDNN)
  return true;
#else
  return false;
#endif
}

/// Cache blocking of the built-in kernel, in elements: MC rows of A, KC of the reduction, NC columns of B.
struct GemmBlocking {
  Eigen::Index mc = 0, kc = 0, nc = 0;
  bool operator==(const GemmBlocking&) const = default;
};

namespace detail {
constexpr int kMR = 14, kNR = 32;
inline std::invalid_argument gemm_error(const std::string& what) {
  return std::invalid_argument("pprl::nn gemm settings: " + what);
}
inline void check_blocking(const GemmBlocking& b) {
  if (b.mc < kMR || b.mc % kMR != 0 || b.mc > 16384)
    throw gemm_error("MC must be a multiple of " + std::to_string(kMR) + " in [14, 16384], got " +
                     std::to_string(b.mc));
  if (b.kc < 16 || b.kc % 16 != 0 || b.kc > 4096)
    throw gemm_error("KC must be a multiple of 16 in [16, 4096], got " + std::to_string(b.kc));
  if (b.nc < kNR || b.nc % kNR != 0 || b.nc > 65536)
    throw gemm_error("NC must be a multiple of " + std::to_string(kNR) + " in [32, 65536], got " +
                     std::to_string(b.nc));
}

// The products that go to Eigen (and to oneDNN's sgemm where it runs on one thread) are cut among the threads
// by bands of C: whole rows when M >= N, else whole columns, each band a product of its own on one thread.
// Eigen's band results have the same bits as the whole product's wherever the cut falls, as long as each cut is
// a multiple of its register tile (see eigen_gemm_reused): Eigen's products are cut into one band per thread,
// and one thread computes a product whole, as it always has. oneDNN's are cut into a number of bands that
// depends on the shape only (onednn_sgemm_parts). Either way the bits do not depend on the thread count.
//
// The threads a product of this shape is cut among: the default team (pprl/core/parallel.hpp: a team of
// another size makes libgomp end and restart pool threads) outside a parallel region for at least 2e6
// multiply-adds, else 1 (inside a region the product is one work item's serial work).
inline int gemm_team(Eigen::Index M, Eigen::Index N, Eigen::Index K) {
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  if (!omp_in_parallel() && static_cast<double>(M) * N * K >= 2.0e6) return omp_get_max_threads();
#else
  (void)M, (void)N, (void)K;
#endif
  return 1;
}

// [start, end) of part p of n parts of `extent`, cut at multiples of `unit`.
inline std::pair<Eigen::Index, Eigen::Index> unit_band(Eigen::Index extent, int p, int n, Eigen::Index unit) {
  const Eigen::Index units = (extent + unit - 1) / unit;
  return {std::min(extent, units * p / n * unit), std::min(extent, units * (p + 1) / n * unit)};
}

// How many products for_gemm_bands has cut into more than one band (for tests: that a cut happens at all).
inline std::atomic<std::int64_t>& banded_gemms() {
  static std::atomic<std::int64_t> count{0};
  return count;
}

// Calls band(i0, i1, j0, j1) for each of `parts` bands of C [M, N] (rows cut at multiples of row_unit when
// M >= N, else columns at multiples of col_unit; fewer bands when C has fewer units, or when bands would be
// shorter than min_band rows or columns), the bands dealt in order to the threads of a team of `team` threads,
// contiguous runs of them per thread, after every_thread() on each of its threads (per-thread scratch grown
// whether or not the thread gets a band, so that which thread gets which band never decides whether a later
// product allocates). With team 1 the bands run in order on the calling thread. The first exception is rethrown
// after the region.
template <class Band, class Every>
void for_gemm_bands(Eigen::Index M, Eigen::Index N, Eigen::Index row_unit, Eigen::Index col_unit,
                    Eigen::Index min_band, int parts, int team, Band&& band, Every&& every_thread) {
  const Eigen::Index row_units = (M + row_unit - 1) / row_unit, col_units = (N + col_unit - 1) / col_unit;
  const bool by_rows = row_units >= 2 && (M >= N || col_units < 2);
  const Eigen::Index extent = by_rows ? M : N, unit = by_rows ? row_unit : col_unit;
  parts = static_cast<int>(std::min<Eigen::Index>(
      {Eigen::Index(parts), by_rows ? row_units : col_units, std::max<Eigen::Index>(1, extent / min_band)}));
  if (parts > 1) banded_gemms().fetch_add(1, std::memory_order_relaxed);
  auto run = [&](int p0, int p1) {
    for (int p = p0; p < p1; ++p) {
      const auto [b0, b1] = unit_band(extent, p, parts, unit);
      if (b1 <= b0) continue;
      if (by_rows)
        band(b0, b1, Eigen::Index(0), N);
      else
        band(Eigen::Index(0), M, b0, b1);
    }
  };
  if (parts <= 1) {
    band(Eigen::Index(0), M, Eigen::Index(0), N);
    return;
  }
  if (team <= 1) {
    run(0, parts);
    return;
  }
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  std::exception_ptr error;
  std::atomic<bool> failed{false};
#pragma omp parallel num_threads(team)
  {
    try {
      every_thread();
      const int t = omp_get_thread_num(), n = omp_get_num_threads();
      run(parts * t / n, parts * (t + 1) / n);
    } catch (...) {
      if (!failed.exchange(true)) error = std::current_exception();
    }
  }
  if (error) std::rethrow_exception(error);
#else
  (void)every_thread;
  run(0, parts);
#endif
}
}  // namespace detail

/// The blocking for a CPU with these per-core cache sizes (0: unknown, a common size is assumed): a KC x NR
/// panel of B of four thirds of L1, an MC x KC block of A a third of L2, and a KC x NC block of B at most a
/// quarter of L3 (capped at 8 MiB). KC is longer than BLIS's "B micro-panel in L1" (2/3 of L1): the panel is
/// reread by every MR panel of A, and the part of it not in L1 comes from L2 at 128 bytes per 28 FMAs, which L2
/// sustains; a longer KC saves whole passes over C (each pass loads and stores every C tile, from memory when C
/// is big). Measured on Zen 5 (48 KiB L1): KC 512 against 256 is 10-15 % faster on the models' tall products,
/// and 512-1024 are alike.
inline GemmBlocking gemm_blocking_for(const cpu::CacheSizes& caches) {
  const Eigen::Index l1 = caches.l1d ? static_cast<Eigen::Index>(caches.l1d) : 32 * 1024;
  const Eigen::Index l2 = caches.l2 ? static_cast<Eigen::Index>(caches.l2) : 512 * 1024;
  const Eigen::Index l3 = caches.l3 ? static_cast<Eigen::Index>(caches.l3) : 8 * 1024 * 1024;
  GemmBlocking b;
  b.kc = std::clamp<Eigen::Index>(l1 * 4 / 3 / (detail::kNR * 4) / 16 * 16, 64, 512);
  b.mc = std::clamp<Eigen::Index>(l2 / 3 / (b.kc * 4) / detail::kMR * detail::kMR, 4 * detail::kMR, 2016);
  const Eigen::Index l3_budget = std::min<Eigen::Index>(l3 / 4, Eigen::Index(8) << 20);
  b.nc = std::clamp<Eigen::Index>(l3_budget / (b.kc * 4) / detail::kNR * detail::kNR, 8 * detail::kNR, 8192);
  detail::check_blocking(b);
  return b;
}

namespace detail {

struct GemmSettings {
  std::atomic<int> backend{0}, precision{0};
  std::atomic<Eigen::Index> mc{0}, kc{0}, nc{0};
};

inline GemmBackend available_backend(GemmBackend b) {
  if (b == GemmBackend::onednn && !have_onednn())
    throw gemm_error("backend 'onednn' asked for, but this build has no oneDNN (PPRL_WITH_ONEDNN)");
  return b;
}

inline GemmBackend parse_backend(const std::string& s) {
  if (s == "builtin") return GemmBackend::builtin;
  if (s == "onednn") return available_backend(GemmBackend::onednn);
  throw gemm_error("unknown backend '" + s + "' (builtin or onednn)");
}

// First use: the CPU's blocking, then the environment: PPRL_GEMM_BACKEND=builtin|onednn,
// PPRL_GEMM_BLOCKING=MC,KC,NC (a bad value throws std::invalid_argument, on every use until it is fixed).
inline GemmSettings& settings() {
  static GemmSettings* s = [] {
    GemmBlocking b = gemm_blocking_for(cpu::cache_sizes());
    GemmBackend backend = GemmBackend::builtin;
    if (const char* env = std::getenv("PPRL_GEMM_BACKEND"); env && *env) backend = parse_backend(env);
    if (const char* env = std::getenv("PPRL_GEMM_BLOCKING"); env && *env) {
      long long mc = 0, kc = 0, nc = 0;
      char tail = 0;
      if (std::sscanf(env, "%lld,%lld,%lld%c", &mc, &kc, &nc, &tail) != 3)
        throw gemm_error(std::string("PPRL_GEMM_BLOCKING must be MC,KC,NC, got '") + env + "'");
      b = {mc, kc, nc};
      check_blocking(b);
    }
    auto* p = new GemmSettings;  // never destroyed: gemm may run in other static destructors
    p->backend = static_cast<int>(backend);
    p->mc = b.mc;
    p->kc = b.kc;
    p->nc = b.nc;
    return p;
  }();
  return *s;
}

}  // namespace detail

inline GemmBackend gemm_backend() { return static_cast<GemmBackend>(detail::settings().backend.load()); }
/// Chooses the backend for all later products (throws std::invalid_argument for oneDNN in a build without it).
inline void set_gemm_backend(GemmBackend b) {
  detail::settings().backend = static_cast<int>(detail::available_backend(b));
}
inline MatmulPrecision matmul_precision() {
  return static_cast<MatmulPrecision>(detail::settings().precision.load());
}
inline void set_matmul_precision(MatmulPrecision p) { detail::settings().precision = static_cast<int>(p); }
inline GemmBlocking gemm_blocking() {
  auto& s = detail::settings();
  return {s.mc.load(), s.kc.load(), s.nc.load()};
}
/// Sets the built-in kernel's blocking (validated: MC a multiple of 14, KC of 16, NC of 32).
inline void set_gemm_blocking(const GemmBlocking& b) {
  detail::check_blocking(b);
  auto& s = detail::settings();
  s.mc = b.mc;
  s.kc = b.kc;
  s.nc = b.nc;
}

/// Sets the matmul precision for a scope and restores the previous one on exit.
class MatmulPrecisionScope {
 public:
  explicit MatmulPrecisionScope(MatmulPrecision p) : saved_(matmul_precision()) { set_matmul_precision(p); }
  ~MatmulPrecisionScope() { set_matmul_precision(saved_); }
  MatmulPrecisionScope(const MatmulPrecisionScope&) = delete;
  MatmulPrecisionScope& operator=(const MatmulPrecisionScope&) = delete;

 private:
  MatmulPrecision saved_;
};

namespace detail {

/// A growable buffer of 64-byte-aligned 32-bit words (packed panels must not split cache lines on their loads).
class AlignedBuffer {
 public:
  AlignedBuffer() = default;
  AlignedBuffer(const AlignedBuffer&) = delete;
  AlignedBuffer& operator=(const AlignedBuffer&) = delete;
  ~AlignedBuffer() { ::operator delete(data_, std::align_val_t{64}); }
  void reserve(std::size_t words) {
    if (words <= size_) return;
    ::operator delete(data_, std::align_val_t{64});
    data_ = nullptr;
    size_ = 0;
    data_ = static_cast<std::uint32_t*>(::operator new(words * 4, std::align_val_t{64}));
    size_ = words;
  }
  float* floats() { return reinterpret_cast<float*>(data_); }
  std::uint32_t* words() { return data_; }
  const std::uint32_t* words() const { return data_; }

 private:
  std::uint32_t* data_ = nullptr;
  std::size_t size_ = 0;
};

// Per-thread packing buffers: [0] for A, [1] for B.
inline AlignedBuffer& pack_buffer(int which) {
  thread_local AlignedBuffer buffers[2];
  return buffers[which];
}

// B packed ahead of the product (PackedWeight below): the pass over K that starts at p * kc_pass holds every
// NR-column panel of B, panel j at words + pass_offset[p] + j * depth * NR (depth: the pass's k, or its pairs
// of k); a region whose columns start at column first_panel * NR reads from panel first_panel on.
struct PrepackedB {
  const std::uint32_t* words = nullptr;
  const Eigen::Index* pass_offset = nullptr;
  Eigen::Index first_panel = 0;
};

/// A weight W [N, K] (row-major, row stride ld) packed once as the B = W^T of y = x W^T, in the layout
/// gemm_region reads (PrepackedB), for one blocking and one matmul precision (InferencePack owns one).
class PackedWeight {
 public:
  bool matches(const float* w, Eigen::Index n, Eigen::Index k, Eigen::Index ld, const GemmBlocking& blk,
               bool bf16) const {
    return packed_ && source_ == w && n_ == n && k_ == k && ld_ == ld && blk_ == blk && bf16_ == bf16;
  }
  /// Packs W (allocates: the first use, or a change of shape, blocking or precision).
  void pack(const float* w, Eigen::Index n, Eigen::Index k, Eigen::Index ld, const GemmBlocking& blk, bool bf16);
  /// The packed panels for a region whose columns start at first_panel * NR.
  PrepackedB at_panel(Eigen::Index first_panel) const { return {buf_.words(), offsets_.data(), first_panel}; }

 private:
  AlignedBuffer buf_;
  std::vector<Eigen::Index> offsets_;  // per pass over K, in words
  const float* source_ = nullptr;
  Eigen::Index n_ = 0, k_ = 0, ld_ = 0;
  GemmBlocking blk_{};
  bool bf16_ = false, packed_ = false;
};

#if defined(__AVX512F__)

// In-register transpose of a 16 x 16 float block: r[i][j] becomes r[j][i].
inline void transpose16(__m512 (&r)[16]) {
  __m512 t[16];
  for (int i = 0; i < 16; i += 2) {
    t[i] = _mm512_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm512_unpackhi_ps(r[i], r[i + 1]);
  }
  for (int i = 0; i < 16; i += 4) {
    const __m512d a = _mm512_castps_pd(t[i]), b = _mm512_castps_pd(t[i + 1]);
    const __m512d c = _mm512_castps_pd(t[i + 2]), d = _mm512_castps_pd(t[i + 3]);
    r[i] = _mm512_castpd_ps(_mm512_unpacklo_pd(a, c));
    r[i + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(a, c));
    r[i + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(b, d));
    r[i + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(b, d));
  }
  for (int h = 0; h < 16; h += 8)
    for (int i = 0; i < 4; ++i) {
      t[h + i] = _mm512_shuffle_f32x4(r[h + i], r[h + i + 4], 0x88);
      t[h + i + 4] = _mm512_shuffle_f32x4(r[h + i], r[h + i + 4], 0xdd);
    }
  for (int i = 0; i < 8; ++i) {
    r[i] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0x88);
    r[i + 8] = _mm512_shuffle_f32x4(t[i], t[i + 8], 0xdd);
  }
}

// Gathers up to 16 strided runs (run c starts at src + c * run_stride, is contiguous, and `lines` of them are
// real, the rest zero) and writes, for each of the kk <= 16 positions along the runs, the `width` values across
// the runs to dst + k * dst_stride (aligned when dst_stride is a multiple of 16).
inline void transpose_runs(const float* src, Eigen::Index run_stride, int lines, int kk, float* dst,
                           Eigen::Index dst_stride, int width) {
  __m512 r[16];
  const __mmask16 mk = static_cast<__mmask16>(kk >= 16 ? 0xFFFF : (1u << kk) - 1);
  // 16 strided streams defeat the hardware prefetchers: asking for each run's line 4 blocks ahead gives 1.5x
  // the bandwidth when the operand comes from memory (a batch-1 forward's weights: 12 to 20 GB/s on Zen 5)
  // (the address may lie past the operand's end: a prefetch never faults, and it is formed as an integer)
  for (int c = 0; c < lines; ++c)
    _mm_prefetch(reinterpret_cast<const char*>(reinterpret_cast<std::uintptr_t>(src + c * run_stride) + 256),
                 _MM_HINT_T0);
  for (int c = 0; c < 16; ++c)
    r[c] = c < lines ? _mm512_maskz_loadu_ps(mk, src + c * run_stride) : _mm512_setzero_ps();
  transpose16(r);
  if (width == 16) {
    for (int k = 0; k < kk; ++k) _mm512_storeu_ps(dst + k * dst_stride, r[k]);
  } else {
    const __mmask16 mw = static_cast<__mmask16>((1u << width) - 1);
    for (int k = 0; k < kk; ++k) _mm512_mask_storeu_ps(dst + k * dst_stride, mw, r[k]);
  }
}

// Packs rows [i0, i0+mc) x cols [k0, k0+kc) of A into MR-row panels, k-major within a panel; pads with zeros.
inline void pack_a(Operand<float> A, Eigen::Index i0, Eigen::Index mc, Eigen::Index k0, Eigen::Index kc, float* out) {
  if (A.row_stride == 1) {  // A transposed in memory (a weight gradient's dy^T): each k is mc contiguous values
    // k outermost, so that A is read as a stream of whole rows (panel by panel, each row's lines would be
    // fetched again for every panel: a strided walk the hardware prefetchers follow poorly)
    const Eigen::Index panels = (mc + kMR - 1) / kMR;
    const __mmask16 last = static_cast<__mmask16>((1u << (mc - (panels - 1) * kMR)) - 1);
    for (Eigen::Index k = 0; k < kc; ++k) {
      const float* src = A.data + i0 + (k0 + k) * A.col_stride;
      float* dst = out + k * kMR;
      for (Eigen::Index p = 0; p < panels; ++p)
        _mm512_mask_storeu_ps(dst + p * kc * kMR, 0x3FFF,
                              _mm512_maskz_loadu_ps(p + 1 < panels ? __mmask16(0x3FFF) : last, src + p * kMR));
    }
    return;
  }
  for (Eigen::Index p = 0; p < mc; p += kMR) {
    const Eigen::Index rows = std::min<Eigen::Index>(kMR, mc - p);
    float* panel = out + (p / kMR) * kc * kMR;
    if (A.col_stride == 1) {  // rows contiguous along k: transpose 14 x 16 blocks in registers
      const float* src = A.data + (i0 + p) * A.row_stride + k0;
      for (Eigen::Index k = 0; k < kc; k += 16)
        transpose_runs(src + k, A.row_stride, static_cast<int>(rows), static_cast<int>(std::min<Eigen::Index>(16, kc - k)),
                       panel + k * kMR, kMR, kMR);
    } else {
      for (Eigen::Index k = 0; k < kc; ++k) {
        float* dst = panel + k * kMR;
        const float* src = A.data + (i0 + p) * A.row_stride + (k0 + k) * A.col_stride;
        Eigen::Index r = 0;
        for (; r < rows; ++r) dst[r] = src[r * A.row_stride];
        for (; r < kMR; ++r) dst[r] = 0.0f;
      }
    }
  }
}

// Packs rows [k0, k0+kc) x cols [j0, j0+nc) of B into NR-column panels, k-major; pads with zeros.
inline void pack_b(Operand<float> B, Eigen::Index k0, Eigen::Index kc, Eigen::Index j0, Eigen::Index nc, float* out) {
  for (Eigen::Index q = 0; q < nc; q += kNR) {
    const Eigen::Index cols = std::min<Eigen::Index>(kNR, nc - q);
    float* panel = out + (q / kNR) * kc * kNR;
    if (B.col_stride == 1) {
      const __mmask16 m0 = static_cast<__mmask16>(cols >= 16 ? 0xFFFF : (1u << cols) - 1);
      const __mmask16 m1 = static_cast<__mmask16>(cols >= 32 ? 0xFFFF : cols > 16 ? (1u << (cols - 16)) - 1 : 0);
      for (Eigen::Index k = 0; k < kc; ++k) {
        const float* src = B.data + (k0 + k) * B.row_stride + (j0 + q);
        _mm512_store_ps(panel + k * kNR, _mm512_maskz_loadu_ps(m0, src));
        _mm512_store_ps(panel + k * kNR + 16, _mm512_maskz_loadu_ps(m1, src + 16));
      }
    } else if (B.row_stride == 1) {  // B transposed in memory: columns contiguous along k, transposed 16 x 16
      for (int half = 0; half < 2; ++half) {
        const int lines = static_cast<int>(std::clamp<Eigen::Index>(cols - 16 * half, 0, 16));
        const float* src = B.data + k0 + (j0 + q + 16 * half) * B.col_stride;
        for (Eigen::Index k = 0; k < kc; k += 16)
          transpose_runs(src + k, B.col_stride, lines, static_cast<int>(std::min<Eigen::Index>(16, kc - k)),
                         panel + k * kNR + 16 * half, kNR, 16);
      }
    } else {
      for (Eigen::Index k = 0; k < kc; ++k)
        for (Eigen::Index c = 0; c < kNR; ++c) panel[k * kNR + c] = c < cols ? B(k0 + k, j0 + q + c) : 0.0f;
    }
  }
}

// Rounds n packed floats to bfloat16 precision in place (the bf16 mode on CPUs without AVX512-BF16).
inline void round_packed_to_bf16(float* p, Eigen::Index n) {
  for (Eigen::Index i = 0; i < n; ++i) p[i] = round_to_bf16(p[i]);
}

// Asks for the C tile's lines (for writing) before the k loop, so that the stores at its end do not wait on
// memory: the first pass over C finds it in DRAM, and a tile's 28 lines would otherwise miss together.
// (A partial tile's row may end before the second line: a prefetch never faults, and its address is formed as
// an integer.)
inline void prefetch_tile(const float* c, Eigen::Index ldc, int mr) {
  for (int i = 0; i < mr; ++i) {
    const std::uintptr_t row = reinterpret_cast<std::uintptr_t>(c + i * ldc);
    _mm_prefetch(reinterpret_cast<const char*>(row), _MM_HINT_ET0);
    _mm_prefetch(reinterpret_cast<const char*>(row + (kNR - 1) * sizeof(float)), _MM_HINT_ET0);
  }
}

// Stores the mr x nr valid part of a 14 x 32 accumulator tile to C (adding C's values when load_c), then adds
// bias[j] to column j when bias is given (the last pass over K: (C + AB) + b, the order of a separate pass).
inline void store_tile(__m512 (&acc)[kMR][2], float* c, Eigen::Index ldc, int mr, int nr, bool load_c,
                       const float* bias) {
  const __mmask16 m0 = static_cast<__mmask16>(nr >= 16 ? 0xFFFF : (1u << nr) - 1);
  const __mmask16 m1 = static_cast<__mmask16>(nr >= 32 ? 0xFFFF : nr > 16 ? (1u << (nr - 16)) - 1 : 0);
  const __m512 b0 = bias ? _mm512_maskz_loadu_ps(m0, bias) : _mm512_setzero_ps();
  const __m512 b1 = bias ? _mm512_maskz_loadu_ps(m1, bias + 16) : _mm512_setzero_ps();
  if (mr == kMR && nr == kNR) {
    for (int i = 0; i < kMR; ++i) {
      float* row = c + i * ldc;
      if (load_c) {
        acc[i][0] = _mm512_add_ps(acc[i][0], _mm512_loadu_ps(row));
        acc[i][1] = _mm512_add_ps(acc[i][1], _mm512_loadu_ps(row + 16));
      }
      if (bias) {
        acc[i][0] = _mm512_add_ps(acc[i][0], b0);
        acc[i][1] = _mm512_add_ps(acc[i][1], b1);
      }
      _mm512_storeu_ps(row, acc[i][0]);
      _mm512_storeu_ps(row + 16, acc[i][1]);
    }
    return;
  }
  for (int i = 0; i < mr; ++i) {
    float* row = c + i * ldc;
    if (load_c) {
      acc[i][0] = _mm512_add_ps(acc[i][0], _mm512_maskz_loadu_ps(m0, row));
      acc[i][1] = _mm512_add_ps(acc[i][1], _mm512_maskz_loadu_ps(m1, row + 16));
    }
    if (bias) {
      acc[i][0] = _mm512_add_ps(acc[i][0], b0);
      acc[i][1] = _mm512_add_ps(acc[i][1], b1);
    }
    _mm512_mask_storeu_ps(row, m0, acc[i][0]);
    _mm512_mask_storeu_ps(row + 16, m1, acc[i][1]);
  }
}

#define PPRL_GEMM_ROWS(ROW)                                                                                      \
  ROW(0) ROW(1) ROW(2) ROW(3) ROW(4) ROW(5) ROW(6) ROW(7) ROW(8) ROW(9) ROW(10) ROW(11) ROW(12) ROW(13)

// C tile (mr x nr valid of 14 x 32) (+)= Ap panel x Bp panel over kc.
inline void micro_kernel(Eigen::Index kc, const float* __restrict ap, const float* __restrict bp, float* c,
                         Eigen::Index ldc, int mr, int nr, bool load_c, const float* bias) {
  prefetch_tile(c, ldc, mr);
  __m512 acc[kMR][2];
  for (int i = 0; i < kMR; ++i) acc[i][0] = acc[i][1] = _mm512_setzero_ps();
  for (Eigen::Index k = 0; k < kc; ++k) {
    const __m512 b0 = _mm512_load_ps(bp + k * kNR);
    const __m512 b1 = _mm512_load_ps(bp + k * kNR + 16);
    const float* a = ap + k * kMR;
#define PPRL_GEMM_ROW(i)                            \
  {                                                 \
    const __m512 av = _mm512_set1_ps(a[i]);         \
    acc[i][0] = _mm512_fmadd_ps(av, b0, acc[i][0]); \
    acc[i][1] = _mm512_fmadd_ps(av, b1, acc[i][1]); \
  }
    PPRL_GEMM_ROWS(PPRL_GEMM_ROW)
#undef PPRL_GEMM_ROW
  }
  store_tile(acc, c, ldc, mr, nr, load_c, bias);
}

#if defined(__AVX512BF16__)
// bf16 panels hold pairs of consecutive k as one 32-bit word (low half k, high half k+1): a KP x MR panel of A
// and a KP x NR panel of B, KP = ceil(kc / 2), an odd kc padded with a zero k.
inline std::uint32_t bf16_pair(float lo, float hi) {
  return static_cast<std::uint32_t>(to_bf16_bits(lo)) | (static_cast<std::uint32_t>(to_bf16_bits(hi)) << 16);
}
// dst[c] = pair(r0[c], r1[c]) for c < valid (r1 may be null: a zero k), zeros up to width (a multiple of 16).
inline void pack_pairs_interleaved(const float* r0, const float* r1, int valid, int width, std::uint32_t* dst) {
  for (int c = 0; c < width; c += 16) {
    const int n = std::clamp(valid - c, 0, 16);
    const __mmask16 m = static_cast<__mmask16>(n >= 16 ? 0xFFFF : (1u << n) - 1);
    const __m256i lo = reinterpret_cast<__m256i>(_mm512_cvtneps_pbh(_mm512_maskz_loadu_ps(m, r0 + c)));
    __m512i v = _mm512_cvtepu16_epi32(lo);
    if (r1) {
      const __m256i hi = reinterpret_cast<__m256i>(_mm512_cvtneps_pbh(_mm512_maskz_loadu_ps(m, r1 + c)));
      v = _mm512_or_si512(v, _mm512_slli_epi32(_mm512_cvtepu16_epi32(hi), 16));
    }
    if (width - c >= 16)
      _mm512_storeu_si512(dst + c, v);
    else
      _mm512_mask_storeu_epi32(dst + c, static_cast<__mmask16>((1u << (width - c)) - 1), v);
  }
}
// For up to 16 runs of contiguous floats (run c at src + c * run_stride, `lines` of them real, the rest zero):
// dst[q * dst_stride + c] = pair(run_c[2q], run_c[2q + 1]) for q < ceil(kc / 2) and c < width (an odd kc pairs
// the last k with a zero). 32 k at a time: each run's 32 values become 16 pairs in a register, and a 16 x 16
// transpose turns the runs' registers into one register per pair of k (a row of the panel), stored whole; the
// k tail goes value by value.
inline void pack_pairs_runs(const float* src, Eigen::Index run_stride, int lines, Eigen::Index kc, std::uint32_t* dst,
                            Eigen::Index dst_stride, int width) {
  const __mmask16 wm = static_cast<__mmask16>(width >= 16 ? 0xFFFF : (1u << width) - 1);
  Eigen::Index k = 0;
  for (; k + 32 <= kc; k += 32) {
    __m512 r[16];
    for (int c = 0; c < lines; ++c)  // as transpose_runs: each strided stream asked for 256 bytes ahead
      _mm_prefetch(reinterpret_cast<const char*>(reinterpret_cast<std::uintptr_t>(src + c * run_stride + k) + 256),
                   _MM_HINT_T0);
    for (int c = 0; c < 16; ++c) {
      if (c < lines) {
        const float* run = src + c * run_stride + k;
        r[c] = reinterpret_cast<__m512>(_mm512_cvtne2ps_pbh(_mm512_loadu_ps(run + 16), _mm512_loadu_ps(run)));
      } else {
        r[c] = _mm512_setzero_ps();
      }
    }
    transpose16(r);
    for (int w = 0; w < 16; ++w)
      _mm512_mask_storeu_ps(reinterpret_cast<float*>(dst + (k / 2 + w) * dst_stride), wm, r[w]);
  }
  for (; k < kc; k += 2)
    for (int c = 0; c < width; ++c)
      dst[(k / 2) * dst_stride + c] =
          c < lines ? bf16_pair(src[c * run_stride + k], k + 1 < kc ? src[c * run_stride + k + 1] : 0.0f) : 0u;
}

inline void pack_a_bf16(Operand<float> A, Eigen::Index i0, Eigen::Index mc, Eigen::Index k0, Eigen::Index kc,
                        std::uint32_t* out) {
  const Eigen::Index kp = (kc + 1) / 2;
  for (Eigen::Index p = 0; p < mc; p += kMR) {
    const int rows = static_cast<int>(std::min<Eigen::Index>(kMR, mc - p));
    std::uint32_t* panel = out + (p / kMR) * kp * kMR;
    if (A.col_stride == 1) {  // rows contiguous along k
      pack_pairs_runs(A.data + (i0 + p) * A.row_stride + k0, A.row_stride, rows, kc, panel, kMR, kMR);
    } else if (A.row_stride == 1) {
      alignas(64) std::uint32_t tmp[16];
      for (Eigen::Index q = 0; q < kp; ++q) {
        const Eigen::Index k = k0 + 2 * q;
        const float* r0 = A.data + (i0 + p) + k * A.col_stride;
        pack_pairs_interleaved(r0, 2 * q + 1 < kc ? r0 + A.col_stride : nullptr, rows, 16, tmp);
        std::memcpy(panel + q * kMR, tmp, kMR * 4);
      }
    } else {
      for (Eigen::Index q = 0; q < kp; ++q)
        for (int r = 0; r < kMR; ++r) {
          const Eigen::Index k = 2 * q;
          panel[q * kMR + r] =
              r < rows ? bf16_pair(A(i0 + p + r, k0 + k), k + 1 < kc ? A(i0 + p + r, k0 + k + 1) : 0.0f) : 0u;
        }
    }
  }
}

inline void pack_b_bf16(Operand<float> B, Eigen::Index k0, Eigen::Index kc, Eigen::Index j0, Eigen::Index nc,
                        std::uint32_t* out) {
  const Eigen::Index kp = (kc + 1) / 2;
  for (Eigen::Index q0 = 0; q0 < nc; q0 += kNR) {
    const int cols = static_cast<int>(std::min<Eigen::Index>(kNR, nc - q0));
    std::uint32_t* panel = out + (q0 / kNR) * kp * kNR;
    if (B.col_stride == 1) {
      for (Eigen::Index q = 0; q < kp; ++q) {
        const float* r0 = B.data + (k0 + 2 * q) * B.row_stride + j0 + q0;
        pack_pairs_interleaved(r0, 2 * q + 1 < kc ? r0 + B.row_stride : nullptr, cols, kNR, panel + q * kNR);
      }
    } else if (B.row_stride == 1) {  // B transposed in memory (a weight W^T): columns contiguous along k
      for (int half = 0; half < 2; ++half)
        pack_pairs_runs(B.data + k0 + (j0 + q0 + 16 * half) * B.col_stride, B.col_stride,
                        std::clamp(cols - 16 * half, 0, 16), kc, panel + 16 * half, kNR, 16);
    } else {
      for (Eigen::Index q = 0; q < kp; ++q)
        for (int c = 0; c < kNR; ++c) {
          const Eigen::Index k = 2 * q;
          panel[q * kNR + c] =
              c < cols ? bf16_pair(B(k0 + k, j0 + q0 + c), k + 1 < kc ? B(k0 + k + 1, j0 + q0 + c) : 0.0f) : 0u;
        }
    }
  }
}

// C tile (+)= Ap x Bp over kp pairs of k, with vdpbf16ps (two products of bf16 pairs into each float lane).
inline void micro_kernel_bf16(Eigen::Index kp, const std::uint32_t* __restrict ap, const std::uint32_t* __restrict bp,
                              float* c, Eigen::Index ldc, int mr, int nr, bool load_c, const float* bias) {
  prefetch_tile(c, ldc, mr);
  __m512 acc[kMR][2];
  for (int i = 0; i < kMR; ++i) acc[i][0] = acc[i][1] = _mm512_setzero_ps();
  for (Eigen::Index q = 0; q < kp; ++q) {
    const __m512bh b0 = reinterpret_cast<__m512bh>(_mm512_load_si512(bp + q * kNR));
    const __m512bh b1 = reinterpret_cast<__m512bh>(_mm512_load_si512(bp + q * kNR + 16));
    const std::uint32_t* a = ap + q * kMR;
#define PPRL_GEMM_ROW(i)                                                                       \
  {                                                                                            \
    const __m512bh av = reinterpret_cast<__m512bh>(_mm512_set1_epi32(static_cast<int>(a[i]))); \
    acc[i][0] = _mm512_dpbf16_ps(acc[i][0], av, b0);                                           \
    acc[i][1] = _mm512_dpbf16_ps(acc[i][1], av, b1);                                           \
  }
    PPRL_GEMM_ROWS(PPRL_GEMM_ROW)
#undef PPRL_GEMM_ROW
  }
  store_tile(acc, c, ldc, mr, nr, load_c, bias);
}
#endif  // __AVX512BF16__

// Whether the product's packed panels are bf16 pairs for vdpbf16ps (else floats, rounded to bf16 in bf16 mode).
inline bool packs_bf16_pairs([[maybe_unused]] bool bf16) {
#if defined(__AVX512BF16__)
  return bf16;
#else
  return false;
#endif
}

// The length of each pass over K: K cut into equal passes of at most KC (K = 640 at KC 512: two of 320, not
// 512 + 128), each a multiple of the unit (KC counts 2 k per packed word with bf16 pairs).
inline Eigen::Index kc_pass_for(Eigen::Index K, const GemmBlocking& blk, bool pairs) {
  const Eigen::Index kc_step = pairs ? 2 * blk.kc : blk.kc;
  const Eigen::Index passes = (K + kc_step - 1) / kc_step, unit = pairs ? 32 : 16;
  return std::min(kc_step, ((K + passes - 1) / passes + unit - 1) / unit * unit);
}

// One thread's product over a region of C: the BLIS loop nest (jc over NC, pc over KC, ic over MC, then the
// NR and MR panels), with this thread's own packing buffers (B's panels read from `pre` when B was packed
// ahead, with the same blocking and precision).
inline void gemm_region(Eigen::Index M, Eigen::Index N, Eigen::Index K, Operand<float> A, Operand<float> B, float* C,
                        Eigen::Index ldc, bool accumulate, const GemmBlocking& blk, bool bf16,
                        const PrepackedB* pre = nullptr, const float* bias = nullptr) {
  AlignedBuffer& abuf = pack_buffer(0);
  AlignedBuffer& bbuf = pack_buffer(1);
  // sized by the blocking, not by the shape, so that a thread's buffers never grow again in steady state
  abuf.reserve(static_cast<std::size_t>(blk.mc * blk.kc));
  bbuf.reserve(static_cast<std::size_t>(blk.kc * blk.nc));
  const bool dot = packs_bf16_pairs(bf16);  // pairs of k per instruction
  const Eigen::Index kc_pass = kc_pass_for(K, blk, dot);
  for (Eigen::Index jc = 0; jc < N; jc += blk.nc) {
    const Eigen::Index nc = std::min(blk.nc, N - jc);
    for (Eigen::Index pc = 0; pc < K; pc += kc_pass) {
      const Eigen::Index kc = std::min(kc_pass, K - pc);
      const bool load_c = accumulate || pc > 0;
      const float* pass_bias = bias && pc + kc >= K ? bias + jc : nullptr;  // added on the last pass only
      const std::uint32_t* bwords = bbuf.words();
      if (pre) {
        const Eigen::Index depth = dot ? (kc + 1) / 2 : kc;
        bwords = pre->words + pre->pass_offset[pc / kc_pass] + (pre->first_panel + jc / kNR) * depth * kNR;
      } else if (dot) {
#if defined(__AVX512BF16__)
        pack_b_bf16(B, pc, kc, jc, nc, bbuf.words());
#endif
      } else {
        pack_b(B, pc, kc, jc, nc, bbuf.floats());
        if (bf16) round_packed_to_bf16(bbuf.floats(), (nc + kNR - 1) / kNR * kNR * kc);
      }
      const float* bfloats = reinterpret_cast<const float*>(bwords);
      for (Eigen::Index ic = 0; ic < M; ic += blk.mc) {
        const Eigen::Index mc = std::min(blk.mc, M - ic);
        if (dot) {
#if defined(__AVX512BF16__)
          pack_a_bf16(A, ic, mc, pc, kc, abuf.words());
#endif
        } else {
          pack_a(A, ic, mc, pc, kc, abuf.floats());
          if (bf16) round_packed_to_bf16(abuf.floats(), (mc + kMR - 1) / kMR * kMR * kc);
        }
        const Eigen::Index kdepth = dot ? (kc + 1) / 2 : kc;
        for (Eigen::Index jr = 0; jr < nc; jr += kNR) {
          const int nr = static_cast<int>(std::min<Eigen::Index>(kNR, nc - jr));
          for (Eigen::Index ir = 0; ir < mc; ir += kMR) {
            const int mr = static_cast<int>(std::min<Eigen::Index>(kMR, mc - ir));
            float* c = C + (ic + ir) * ldc + jc + jr;
            if (dot) {
#if defined(__AVX512BF16__)
              micro_kernel_bf16(kdepth, abuf.words() + (ir / kMR) * kdepth * kMR, bwords + (jr / kNR) * kdepth * kNR,
                                c, ldc, mr, nr, load_c, pass_bias ? pass_bias + jr : nullptr);
#endif
            } else {
              micro_kernel(kdepth, abuf.floats() + (ir / kMR) * kdepth * kMR, bfloats + (jr / kNR) * kdepth * kNR,
                           c, ldc, mr, nr, load_c, pass_bias ? pass_bias + jr : nullptr);
            }
          }
        }
      }
    }
  }
}

/// How C is cut among `threads` threads: a grid of tm row bands x tn column bands (tm * tn <= threads), bands a
/// multiple of MR rows or NR columns. The grid keeps each region's rows-to-columns ratio closest to one, so that
/// neither operand is packed by many threads.
struct ThreadGrid {
  int tm = 1, tn = 1;
};
inline ThreadGrid thread_grid(Eigen::Index M, Eigen::Index N, int threads) {
  ThreadGrid best;
  double best_score = -1;
  for (int tm = 1; tm <= threads; ++tm) {
    if (threads % tm) continue;
    const int tn = threads / tm;
    const Eigen::Index row_tiles = (M + kMR - 1) / kMR, col_tiles = (N + kNR - 1) / kNR;
    if (tm > row_tiles || tn > col_tiles) continue;
    const double rows = static_cast<double>(M) / tm, cols = static_cast<double>(N) / tn;
    const double score = std::min(rows, cols) / std::max(rows, cols);
    if (score > best_score) {
      best_score = score;
      best = {tm, tn};
    }
  }
  return best;
}


inline void PackedWeight::pack(const float* w, Eigen::Index n, Eigen::Index k, Eigen::Index ld,
                               const GemmBlocking& blk, bool bf16) {
  packed_ = false;
  const bool pairs = packs_bf16_pairs(bf16);
  const Eigen::Index kc_pass = kc_pass_for(k, blk, pairs), panels = (n + kNR - 1) / kNR;
  offsets_.clear();
  std::size_t total = 0;
  for (Eigen::Index pc = 0; pc < k; pc += kc_pass) {
    offsets_.push_back(static_cast<Eigen::Index>(total));
    const Eigen::Index kc = std::min(kc_pass, k - pc);
    total += static_cast<std::size_t>(panels * (pairs ? (kc + 1) / 2 : kc) * kNR);
  }
  buf_.reserve(total);
  const Operand<float> B{w, 1, ld};  // B = W^T: B(k, j) = W(j, k)
  for (std::size_t p = 0; p < offsets_.size(); ++p) {
    const Eigen::Index pc = static_cast<Eigen::Index>(p) * kc_pass, kc = std::min(kc_pass, k - pc);
    std::uint32_t* dst = buf_.words() + offsets_[p];
    if (pairs) {
#if defined(__AVX512BF16__)
      pack_b_bf16(B, pc, kc, 0, n, dst);
#endif
    } else {
      float* f = reinterpret_cast<float*>(dst);
      pack_b(B, pc, kc, 0, n, f);
      if (bf16) round_packed_to_bf16(f, panels * kNR * kc);
    }
  }
  source_ = w;
  n_ = n;
  k_ = k;
  ld_ = ld;
  blk_ = blk;
  bf16_ = bf16;
  packed_ = true;
}

// C = A B (or C += A B) on the built-in kernel, on the default team when the product is big enough; `pre`: B
// already packed for this blocking and precision (a weight's inference pack).
inline void gemm_builtin(Eigen::Index M, Eigen::Index N, Eigen::Index K, Operand<float> A, Operand<float> B, float* C,
                         Eigen::Index ldc, bool accumulate, bool bf16, const GemmBlocking& blk,
                         const PackedWeight* pre = nullptr, const float* bias = nullptr) {
  if (K == 0) {  // C = (accumulate ? C : 0) (+ bias)
    for (Eigen::Index i = 0; i < M; ++i)
      for (Eigen::Index j = 0; j < N; ++j) {
        const float c = accumulate ? C[i * ldc + j] : 0.0f;
        C[i * ldc + j] = bias ? c + bias[j] : c;
      }
    return;
  }
  [[maybe_unused]] const int threads = gemm_team(M, N, K);
  const ThreadGrid grid = thread_grid(M, N, threads);
  if (grid.tm * grid.tn == 1) {
    const PrepackedB whole = pre ? pre->at_panel(0) : PrepackedB{};
    gemm_region(M, N, K, A, B, C, ldc, accumulate, blk, bf16, pre ? &whole : nullptr, bias);
    return;
  }
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
#pragma omp parallel num_threads(threads)
  {
    const int t = omp_get_thread_num();
    // every thread of the team grows its buffers now, whether or not it gets a region, so that which thread
    // gets which region never decides whether a later call allocates
    pack_buffer(0).reserve(static_cast<std::size_t>(blk.mc * blk.kc));
    pack_buffer(1).reserve(static_cast<std::size_t>(blk.kc * blk.nc));
    if (t < grid.tm * grid.tn) {
      const auto [i0, i1] = unit_band(M, t / grid.tn, grid.tm, kMR);
      const auto [j0, j1] = unit_band(N, t % grid.tn, grid.tn, kNR);
      if (i1 > i0 && j1 > j0) {
        const PrepackedB part = pre ? pre->at_panel(j0 / kNR) : PrepackedB{};  // bands start at multiples of NR
        gemm_region(i1 - i0, j1 - j0, K, {A.data + i0 * A.row_stride, A.row_stride, A.col_stride},
                    {B.data + j0 * B.col_stride, B.row_stride, B.col_stride}, C + i0 * ldc + j0, ldc, accumulate, blk,
                    bf16, pre ? &part : nullptr, bias ? bias + j0 : nullptr);
      }
    }
  }
#endif
}
#undef PPRL_GEMM_ROWS
#endif  // __AVX512F__

// C[i, :] += bias for every row, cut by rows among the threads (the pass a fused bias replaces).
template <class T>
void add_bias_rows(Eigen::Index M, Eigen::Index N, T* C, Eigen::Index ldc, const T* bias) {
  using OS = Eigen::OuterStride<>;
  Eigen::Map<Mat<T>, 0, OS> c(C, M, N, OS(ldc));
  const Eigen::Map<const Eigen::Matrix<T, 1, Eigen::Dynamic>> b(bias, N);
  for_row_chunks(M, N, [&](Eigen::Index r0, Eigen::Index r1) { c.middleRows(r0, r1 - r0).rowwise() += b; });
}

// Whether a product of this shape goes to the built-in kernel (see gemm below).
inline bool builtin_shape(Eigen::Index M, Eigen::Index N, Eigen::Index K) {
  return M >= 8 && (N >= 16 || (K >= 1024 && M * N * K >= (Eigen::Index(1) << 18)));
}

}  // namespace detail

inline detail::PackedWeight& InferencePack::packed() const {
  if (!packed_) packed_ = std::make_shared<detail::PackedWeight>();
  return *packed_;
}

}  // namespace pprl::nn

#if defined(PPRL_HAVE_ONEDNN)
#include "pprl/nn/gemm_onednn.hpp"
#endif

namespace pprl::nn {

namespace detail {
// Eigen's blocking for one product with packing buffers the calling thread keeps and only grows: Eigen's own
// (gemm_blocking_space) takes them from the heap on every call once they pass EIGEN_STACK_ALLOCATION_LIMIT
// (128 KB), so that without the built-in kernel every large product allocated. The block sizes are the ones
// Eigen would choose (computeProductBlockingSizes, KcFactor 1, one thread), so the products give the same bits.
template <class T>
class ReusedEigenBlocking : public Eigen::internal::level3_blocking<T, T> {
 public:
  // Eigen's block sizes (mc, kc, nc) for the column-major product of rows x depth by depth x cols
  struct Sizes {
    Eigen::Index mc, kc, nc;
  };
  static Sizes sizes_for(Eigen::Index rows, Eigen::Index cols, Eigen::Index depth) {
    Sizes z{rows, depth, cols};
    Eigen::internal::computeProductBlockingSizes<T, T, 1>(z.kc, z.mc, z.nc, Eigen::Index(1));
    return z;
  }
  // this thread's blocking set to these block sizes, its buffers grown to hold them
  void prepare(const Sizes& z) {
    this->m_mc = z.mc;
    this->m_nc = z.nc;
    this->m_kc = z.kc;
    grow(a_, this->m_mc * this->m_kc, largest(0));
    grow(b_, this->m_kc * this->m_nc, largest(1));
    this->m_blockA = a_.data();
    this->m_blockB = b_.data();
  }
  // grows this thread's buffers to the largest any thread has needed (reserve_gemm_scratch)
  void reserve_largest() {
    grow(a_, largest(0).load(std::memory_order_relaxed), largest(0));
    grow(b_, largest(1).load(std::memory_order_relaxed), largest(1));
  }

 private:
  // the largest A (0) and B (1) block any thread has needed
  static std::atomic<Eigen::Index>& largest(int which) {
    static std::atomic<Eigen::Index> sizes[2]{0, 0};
    return sizes[which];
  }
  using Buffer = std::vector<T, Eigen::aligned_allocator<T>>;  // aligned as Eigen's own blocks
  static void grow(Buffer& v, Eigen::Index n, std::atomic<Eigen::Index>& most) {
    Eigen::Index seen = most.load(std::memory_order_relaxed);
    while (n > seen && !most.compare_exchange_weak(seen, n, std::memory_order_relaxed)) {
    }
    if (v.size() < static_cast<std::size_t>(n)) v.resize(static_cast<std::size_t>(n));
  }
  Buffer a_, b_;
};
template <class T>
ReusedEigenBlocking<T>& reused_eigen_blocking() {
  thread_local ReusedEigenBlocking<T> b;
  return b;
}
// C (row-major, stride ldc) (+)= A B through Eigen's blocked GEMM with the thread's reused buffers, for plain or
// transposed operands, where Eigen's product would take its GEMM path (rows and columns > 1, rows + columns +
// depth >= EIGEN_GEMM_TO_COEFFBASED_THRESHOLD): what c.noalias() (+)= a * b computes, without its allocations.
// Returns false for the shapes and layouts it leaves to that expression.
//
// On `team` threads (gemm_team) C is cut into bands (for_gemm_bands), every band with the whole product's block
// sizes. Eigen computes the column-major product B^T A^T: C's columns are its rows, in blocks of mc, each block
// run through register tiles of mr rows (then smaller tiles, with other sums, for the block's last rows); C's
// rows are its columns, in blocks of nc, each run in tiles of nr columns (then one at a time for the block's
// last ones); K in passes of kc. With the same (mc, kc, nc) in every band, C's rows cut at multiples of nr (nc is
// a multiple of nr, or holds all of M), and C's columns at multiples of mc, every element of C goes through the
// same tile and the same kc passes as in the whole product: the same bits (tests/test_gemm.cpp checks it).
template <class T>
bool eigen_gemm_reused(Eigen::Index M, Eigen::Index N, Eigen::Index K, Operand<T> A, Operand<T> B, T* C,
                       Eigen::Index ldc, bool accumulate, int team = 1) {
  if (M <= 1 || N <= 1 || K <= 0 || M + N + K < EIGEN_GEMM_TO_COEFFBASED_THRESHOLD) return false;
  if (Eigen::nbThreads() > 1) return false;  // a program that fixed Eigen's threads gets Eigen's parallel GEMM
  const bool a_rows = A.col_stride == 1, b_rows = B.col_stride == 1;
  if ((!a_rows && A.row_stride != 1) || (!b_rows && B.row_stride != 1)) return false;
  const Eigen::Index lda = a_rows ? A.row_stride : A.col_stride, ldb = b_rows ? B.row_stride : B.col_stride;
  using Blocking = ReusedEigenBlocking<T>;
  const typename Blocking::Sizes whole = Blocking::sizes_for(N, M, K);  // a row-major C is computed as B^T A^T
  auto band = [&](Eigen::Index i0, Eigen::Index i1, Eigen::Index j0, Eigen::Index j1) {
    const Eigen::Index m = i1 - i0, n = j1 - j0;
    const T* a = A.data + i0 * A.row_stride;
    const T* b = B.data + j0 * B.col_stride;
    T* c = C + i0 * ldc + j0;
    if (!accumulate)
      for (Eigen::Index i = 0; i < m; ++i) std::fill_n(c + i * ldc, n, T(0));
    auto& blocking = reused_eigen_blocking<T>();
    blocking.prepare(whole);
    auto run = [&](auto a_order, auto b_order) {
      Eigen::internal::general_matrix_matrix_product<Eigen::Index, T, decltype(a_order)::value, false, T,
                                                     decltype(b_order)::value, false, Eigen::RowMajor,
                                                     1>::run(m, n, K, a, lda, b, ldb, c, 1, ldc, T(1), blocking,
                                                             nullptr);
    };
    using R = std::integral_constant<int, Eigen::RowMajor>;
    using Cm = std::integral_constant<int, Eigen::ColMajor>;
    if (a_rows && b_rows)
      run(R{}, R{});
    else if (a_rows)
      run(R{}, Cm{});
    else if (b_rows)
      run(Cm{}, R{});
    else
      run(Cm{}, Cm{});
  };
  const Eigen::Index nr = Eigen::internal::gebp_traits<T, T>::nr;
  const Eigen::Index row_unit = whole.nc >= M || whole.nc % nr == 0 ? nr : whole.nc;
  const Eigen::Index col_unit = std::min(whole.mc, N);
  for_gemm_bands(M, N, row_unit, col_unit, 32, team, team, band, [] { reused_eigen_blocking<T>().reserve_largest(); });
  return true;
}
}  // namespace detail

/// C[M,N] (row-major with row stride ldc) = A B, or C += A B when accumulate; then, when bias (N values) is
/// given, C += bias on every row (fused into the built-in kernel's last store: the same bits as a separate pass).
template <class T>
void gemm(Eigen::Index M, Eigen::Index N, Eigen::Index K, Operand<T> A, Operand<T> B, T* C, Eigen::Index ldc,
          bool accumulate, const T* bias = nullptr) {
  if (M == 0 || N == 0) return;
  if constexpr (std::is_same_v<T, float>) {
    const bool bf16 = matmul_precision() == MatmulPrecision::bf16;
#if defined(PPRL_HAVE_ONEDNN)
    if (gemm_backend() == GemmBackend::onednn && detail::onednn_gemm(M, N, K, A, B, C, ldc, accumulate, bf16)) {
      if (bias) detail::add_bias_rows(M, N, C, ldc, bias);
      return;
    }
#endif
#if defined(__AVX512F__)
    // the 14 x 32 micro-kernel pads a thin product to whole tiles (an N = 1 output layer would do 32 times its
    // work): thin shapes go to Eigen's matrix-vector and small-matrix kernels. A long reduction with few
    // columns (the weight gradient of a narrow input layer, K = every point of the batch) stays here: Eigen's
    // blocking buffers for it would come from the heap on every call, and the padding costs little beside K.
    if (detail::builtin_shape(M, N, K)) {
      detail::gemm_builtin(M, N, K, A, B, C, ldc, accumulate, bf16, gemm_blocking(), nullptr, bias);
      return;
    }
#endif
    (void)bf16;
  }
  // Eigen with each operand mapped in its own storage order (a transposed operand is a column-major map), so
  // that its matrix-vector and small-matrix kernels read memory contiguously. Its blocked GEMM runs through
  // eigen_gemm_reused, cut by bands among the threads; never through Eigen's own OpenMP GEMM, which allocates its
  // blocking buffers on every call, opens teams whose size depends on the shape (see pprl/core/parallel.hpp) and
  // gives bits that depend on the thread count. Eigen reads the thread count from this thread's OpenMP setting,
  // set to 1 here and restored on return (unless the program fixed it with Eigen::setNbThreads).
  const int team = detail::gemm_team(M, N, K);  // read before the serial scope below
#if defined(PPRL_HAVE_OPENMP) && defined(_OPENMP)
  struct SerialEigen {
    int saved = omp_get_max_threads();
    SerialEigen() {
      if (saved != 1) omp_set_num_threads(1);
    }
    ~SerialEigen() {
      if (saved != 1) omp_set_num_threads(saved);
    }
  } serial_eigen;
#endif
  if (detail::eigen_gemm_reused(M, N, K, A, B, C, ldc, accumulate, team)) {
    if (bias) detail::add_bias_rows(M, N, C, ldc, bias);
    return;
  }
  using OS = Eigen::OuterStride<>;
  using RMat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  using CMat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::ColMajor>;
  Eigen::Map<RMat, 0, OS> c(C, M, N, OS(ldc));
  auto product = [&](const auto& a, const auto& b) {
    if (accumulate)
      c.noalias() += a * b;
    else
      c.noalias() = a * b;
  };
  auto with_b = [&](const auto& a) {
    if (B.col_stride == 1)
      product(a, Eigen::Map<const RMat, 0, OS>(B.data, K, N, OS(B.row_stride)));
    else if (B.row_stride == 1)
      product(a, Eigen::Map<const CMat, 0, OS>(B.data, K, N, OS(B.col_stride)));
    else
      product(a, RMat::NullaryExpr(K, N, [&](Eigen::Index i, Eigen::Index j) { return B(i, j); }).eval());
  };
  if (A.col_stride == 1)
    with_b(Eigen::Map<const RMat, 0, OS>(A.data, M, K, OS(A.row_stride)));
  else if (A.row_stride == 1)
    with_b(Eigen::Map<const CMat, 0, OS>(A.data, M, K, OS(A.col_stride)));
  else
    with_b(RMat::NullaryExpr(M, K, [&](Eigen::Index i, Eigen::Index j) { return A(i, j); }).eval());
  if (bias) detail::add_bias_rows(M, N, C, ldc, bias);
}

/// Grows the calling thread's packing buffers of the built-in kernel to the current blocking (what its first
/// product would do). A region whose items each run their products serially on one thread (the shards of a
/// sharded SAC update: parallel_shards) calls it on every thread first, so that which thread gets which item
/// never decides whether a product allocates.
inline void reserve_gemm_scratch() {
#if defined(__AVX512F__)
  const GemmBlocking blk = gemm_blocking();
  detail::pack_buffer(0).reserve(static_cast<std::size_t>(blk.mc * blk.kc));
  detail::pack_buffer(1).reserve(static_cast<std::size_t>(blk.kc * blk.nc));
#endif
  // the products that go to Eigen: its blocks as large as any thread has needed so far
  detail::reused_eigen_blocking<float>().reserve_largest();
  detail::reused_eigen_blocking<double>().reserve_largest();
}

/// f(s) for s in [0, n) on the default team (pprl::parallel_for), each item's work serial on its thread, after
/// every thread's product scratch is grown (reserve_gemm_scratch).
template <class F>
void parallel_shards(std::int64_t n, F&& f) {
  on_every_thread([] { reserve_gemm_scratch(); });
  parallel_for(n, 0, std::forward<F>(f));
  // and after them, to what the largest item needed (products that go to Eigen grow with the shapes, and which
  // thread ran the largest one must not decide whether the next region allocates)
  on_every_thread([] { reserve_gemm_scratch(); });
}

/// y (=|+=) x W^T (+ bias, N values, when given) for row-major x [M, K], W [N, K] (any Eigen expression with
/// data() and outerStride()).
template <class T, class X, class W, class Y>
void matmul_nt(const X& x, const W& w, Y& y, bool accumulate = false, const T* bias = nullptr) {
  gemm<T>(x.rows(), w.rows(), x.cols(), {x.data(), x.outerStride(), 1}, {w.data(), 1, w.outerStride()}, y.data(),
          y.outerStride(), accumulate, bias);
}
/// y = x W^T (+ bias) for a weight parameter W [N, K]: matmul_nt on its value, through its inference pack where
/// that is on (nn::Frozen; the built-in backend, float): W is packed on first use (and again only when the
/// blocking or the matmul precision has changed since), not on every call. Same products, same bits.
template <class T, class X, class Y>
void matmul_nt(const X& x, const Param<T>& w, Y& y, const T* bias = nullptr) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    const Eigen::Index M = x.rows(), N = w.value.rows(), K = x.cols();
    if (w.pack.enabled() && M > 0 && K > 0 && w.value.cols() == K && gemm_backend() == GemmBackend::builtin &&
        detail::builtin_shape(M, N, K)) {
      const bool bf16 = matmul_precision() == MatmulPrecision::bf16;
      const GemmBlocking blk = gemm_blocking();
      detail::PackedWeight& pw = w.pack.packed();
      const float* wd = w.value.data();
      if (!pw.matches(wd, N, K, w.value.outerStride(), blk, bf16)) pw.pack(wd, N, K, w.value.outerStride(), blk, bf16);
      detail::gemm_builtin(M, N, K, {x.data(), x.outerStride(), 1}, {wd, 1, w.value.outerStride()}, y.data(),
                           y.outerStride(), false, bf16, blk, &pw, bias);
      return;
    }
  }
#endif
  matmul_nt<T>(x, w.value, y, false, bias);
}

/// y (=|+=) x W for row-major x [M, K], W [K, N].
template <class T, class X, class W, class Y>
void matmul_nn(const X& x, const W& w, Y& y, bool accumulate = false) {
  gemm<T>(x.rows(), w.cols(), x.cols(), {x.data(), x.outerStride(), 1}, {w.data(), w.outerStride(), 1}, y.data(),
          y.outerStride(), accumulate);
}
/// y (=|+=) a^T b for row-major a [K, M], b [K, N].
template <class T, class A, class B, class Y>
void matmul_tn(const A& a, const B& b, Y& y, bool accumulate = false) {
  gemm<T>(a.cols(), b.cols(), a.rows(), {a.data(), 1, a.outerStride()}, {b.data(), b.outerStride(), 1}, y.data(),
          y.outerStride(), accumulate);
}

}  // namespace pprl::nn
