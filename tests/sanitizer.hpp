#pragma once
// PPRL_TEST_ASAN is defined when the test is compiled with AddressSanitizer (GCC's __SANITIZE_ADDRESS__, clang's
// __has_feature(address_sanitizer)): the sanitizer stage of scripts/test.sh.
#if defined(__SANITIZE_ADDRESS__)
#define PPRL_TEST_ASAN 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
#define PPRL_TEST_ASAN 1
#endif
#endif
