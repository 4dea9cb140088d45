#pragma once
// Every benchmark run says which CPU it ran on: the model name and the ISA extensions that matter to the
// kernels (from /proc/cpuinfo; "unknown" where it cannot be read), and the extensions this binary was compiled
// for. Added to Google Benchmark's context (printed in the console header, "context" in --benchmark_format=json)
// when the binary starts: including this header is enough.
#include <benchmark/benchmark.h>

#include <fstream>

#include "pprl/core/cpu.hpp"
#include "pprl/nn/gemm.hpp"
#include <set>
#include <sstream>
#include <string>

namespace pprl::bench {

/// The CPU model and its relevant ISA flags, as /proc/cpuinfo lists them (the first processor's).
struct CpuInfo {
  std::string model = "unknown";
  std::string isa = "unknown";
};

inline CpuInfo read_cpu_info(const char* path = "/proc/cpuinfo") {
  // in the order of the kernels' preference
  static const char* const interesting[] = {"sse4_2",     "avx",         "fma",      "avx2",     "avx_vnni",
                                            "avx512f",    "avx512dq",    "avx512bw", "avx512vl", "avx512_vnni",
                                            "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8"};
  CpuInfo info;
  std::ifstream in(path);
  if (!in) return info;
  std::string line;
  bool have_model = false, have_flags = false;
  auto value_of = [](const std::string& l) {
    const auto colon = l.find(':');
    if (colon == std::string::npos) return std::string();
    const auto start = l.find_first_not_of(" \t", colon + 1);
    return start == std::string::npos ? std::string() : l.substr(start);
  };
  while ((!have_model || !have_flags) && std::getline(in, line)) {
    if (!have_model && line.rfind("model name", 0) == 0) {
      const std::string v = value_of(line);
      if (!v.empty()) info.model = v;
      have_model = true;
    } else if (!have_flags && line.rfind("flags", 0) == 0) {
      std::set<std::string> flags;
      std::istringstream words(value_of(line));
      for (std::string w; words >> w;) flags.insert(w);
      std::string isa;
      for (const char* f : interesting)
        if (flags.count(f)) {
          if (!isa.empty()) isa += ' ';
          isa += f;
        }
      info.isa = isa.empty() ? "none of interest" : isa;
      have_flags = true;
    }
  }
  return info;
}

/// The ISA extensions the compiler was allowed to use for this binary (-march).
inline std::string compiled_isa() {
  std::string s;
  auto add = [&](const char* f) {
    if (!s.empty()) s += ' ';
    s += f;
  };
#if defined(__AVX2__)
  add("avx2");
#endif
#if defined(__FMA__)
  add("fma");
#endif
#if defined(__AVX512F__)
  add("avx512f");
#endif
#if defined(__AVX512BW__)
  add("avx512bw");
#endif
#if defined(__AVX512VNNI__)
  add("avx512_vnni");
#endif
#if defined(__AVX512BF16__)
  add("avx512_bf16");
#endif
#if defined(__AMX_TILE__)
  add("amx_tile");
#endif
  return s.empty() ? "baseline" : s;
}

/// Adds cpu_model, cpu_isa, compiled_isa, the cache sizes, the GEMM blocking and backends, and AMX's state to
/// the benchmark context.
inline bool add_cpu_context() {
  const CpuInfo info = read_cpu_info();
  benchmark::AddCustomContext("cpu_model", info.model);
  benchmark::AddCustomContext("cpu_isa", info.isa);
  benchmark::AddCustomContext("compiled_isa", compiled_isa());
  // what the products will use: the caches the blocking came from, the blocking, AMX availability
  const cpu::CacheSizes c = cpu::cache_sizes();
  benchmark::AddCustomContext("caches_l1d_l2_l3", std::to_string(c.l1d >> 10) + " KiB / " + std::to_string(c.l2 >> 10) +
                                                      " KiB / " + std::to_string(c.l3 >> 20) + " MiB");
  const nn::GemmBlocking b = nn::gemm_blocking();
  benchmark::AddCustomContext("gemm_blocking_mc_kc_nc",
                              std::to_string(b.mc) + " / " + std::to_string(b.kc) + " / " + std::to_string(b.nc));
  benchmark::AddCustomContext("gemm_backends", nn::have_onednn() ? "builtin onednn" : "builtin");
  benchmark::AddCustomContext("amx", cpu::cpu_has_amx_bf16() ? (cpu::request_amx() ? "granted" : "refused by the OS")
                                                             : "not on this CPU");
  return true;
}

/// Runs once at start-up in every binary that includes this header.
inline const bool cpu_context_added = add_cpu_context();

}  // namespace pprl::bench
