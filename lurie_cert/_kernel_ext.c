/* The translation unit of the compiled kernel (lurie_cert._lckernel): _kernel.c plus build glue.
 *
 * setup.py compiles this file into a plain shared library with the extension's name, so that
 * pip puts it in a platform wheel; lurie_cert.fasteval loads it with ctypes (no Python C API
 * is used).  The glue:
 *
 *  - SIMD by function multiversioning: with GCC or Clang on x86-64 ELF targets, the batch
 *    entry points are compiled for the baseline, x86-64-v3 (AVX2, FMA) and x86-64-v4
 *    (AVX-512) and the dynamic loader picks one for the running CPU (ifunc), instead of
 *    -march=native, which ties a binary to the build machine.  Elsewhere, or with
 *    -DLC_NO_CLONES (setup.py retries with it when the compiler refuses the attribute), the
 *    code is the plain portable one.
 *  - What the loader checks before calling anything: the ABI number, the hash of the sources
 *    this binary was compiled from, and the sizes of the two structs.
 */
#if !defined(LC_NO_CLONES) && defined(__x86_64__) && defined(__ELF__) && defined(__GNUC__) && defined(__has_attribute)
#if __has_attribute(target_clones)
#define LC_CLONES __attribute__((target_clones("default", "arch=x86-64-v3", "arch=x86-64-v4")))
#define LC_HAVE_CLONES 1
#endif
#endif

#include "_kernel.c"

#ifndef LC_SOURCE_HASH
#define LC_SOURCE_HASH "unknown"
#endif

#if defined(_WIN32)
#define LC_EXPORT __declspec(dllexport)
#else
#define LC_EXPORT __attribute__((visibility("default")))
#endif

LC_EXPORT const char *lc_source_hash(void) { return LC_SOURCE_HASH; }
LC_EXPORT int64_t lc_sizeof_dims(void) { return (int64_t)sizeof(lc_dims); }
LC_EXPORT int64_t lc_sizeof_weights(void) { return (int64_t)sizeof(lc_weights); }

/* The variant the loader dispatches to on this CPU (as the ifunc resolver chooses it). */
LC_EXPORT const char *lc_simd_target(void)
{
#ifdef LC_HAVE_CLONES
    __builtin_cpu_init();
    if (__builtin_cpu_supports("x86-64-v4")) return "x86-64-v4";
    if (__builtin_cpu_supports("x86-64-v3")) return "x86-64-v3";
    return "x86-64 (baseline)";
#else
    return "portable (no multiversioning)";
#endif
}

#if defined(_WIN32)
/* setuptools links an extension with /EXPORT:PyInit_<name>; the module is never imported. */
LC_EXPORT void *PyInit__lckernel(void) { return 0; }
#endif
