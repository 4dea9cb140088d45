#pragma once
// What the CPU the program runs on offers the kernels: its data-cache sizes (from which the GEMM chooses its
// blocking) and whether AMX tiles may be used (the CPU has them, the OS saves their state, and on Linux the
// process was granted the permission to use them; Linux 5.16+ requires each process to ask for it with
// arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) before its first tile instruction).
#include <cstddef>
#include <mutex>

#if defined(__x86_64__) || defined(__i386__)
#include <cpuid.h>
#endif
#if defined(__linux__)
#include <sys/syscall.h>
#include <unistd.h>
#endif

namespace pprl::cpu {

/// Per-core data-cache sizes in bytes (0 where unknown). L3 is the whole cache as the OS reports it.
struct CacheSizes {
  std::size_t l1d = 0, l2 = 0, l3 = 0;
};

/// The sizes the C library reports (sysconf, which reads CPUID on x86, Intel's and AMD's leaves alike).
inline CacheSizes cache_sizes() {
  CacheSizes c;
#if defined(__linux__) && defined(_SC_LEVEL1_DCACHE_SIZE)
  auto get = [](int name) {
    const long v = sysconf(name);
    return v > 0 ? static_cast<std::size_t>(v) : std::size_t{0};
  };
  c.l1d = get(_SC_LEVEL1_DCACHE_SIZE);
  c.l2 = get(_SC_LEVEL2_CACHE_SIZE);
  c.l3 = get(_SC_LEVEL3_CACHE_SIZE);
#endif
  return c;
}

/// Whether the CPU reports AMX-BF16 tiles (CPUID leaf 7: AMX-BF16 is EDX bit 22, AMX-TILE bit 24) and the OS
/// enables their state in XCR0 (bits 17 and 18, XTILECFG and XTILEDATA).
inline bool cpu_has_amx_bf16() {
#if defined(__x86_64__)
  unsigned a = 0, b = 0, c = 0, d = 0;
  if (!__get_cpuid_count(7, 0, &a, &b, &c, &d)) return false;
  const bool tiles = (d >> 24) & 1u, bf16 = (d >> 22) & 1u;
  if (!tiles || !bf16) return false;
  if (!__get_cpuid(1, &a, &b, &c, &d) || !((c >> 27) & 1u)) return false;  // OSXSAVE: xgetbv is usable
  unsigned lo = 0, hi = 0;
  __asm__ volatile("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
  return ((lo >> 17) & 3u) == 3u;
#else
  return false;
#endif
}

/// Asks Linux for the AMX tile-data permission (once per process) and says whether AMX may now be used: false,
/// and nothing changed, on a CPU without AMX, a kernel that does not know the request, or a refusal.
inline bool request_amx() {
  static std::once_flag once;
  static bool granted = false;
  std::call_once(once, [] {
    if (!cpu_has_amx_bf16()) return;
#if defined(__linux__) && defined(__x86_64__) && defined(SYS_arch_prctl)
    constexpr long kReqXcompPerm = 0x1023, kGetXcompPerm = 0x1022, kXfeatureXtiledata = 18;
    if (syscall(SYS_arch_prctl, kReqXcompPerm, kXfeatureXtiledata) != 0) return;
    unsigned long long bitmask = 0;
    if (syscall(SYS_arch_prctl, kGetXcompPerm, &bitmask) != 0) return;
    granted = (bitmask >> kXfeatureXtiledata) & 1ull;
#endif
  });
  return granted;
}

}  // namespace pprl::cpu
