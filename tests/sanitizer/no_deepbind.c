/*
 * Sanitizer runs only (tests/sanitizer/run.sh): dlopen without RTLD_DEEPBIND.
 *
 * CasADi's wheels open their solver plugins (IPOPT, ...) with RTLD_DEEPBIND, which the
 * AddressSanitizer runtime refuses (it aborts: google/sanitizers#611). Preloaded before the
 * sanitizer runtime, this dlopen clears the flag and hands the call on to the next dlopen
 * (the sanitizer's interceptor, then the C library's), so that IPOPT nominals can run in the
 * same process as the sanitized delayshield libraries. Never used outside sanitizer runs.
 */
#define _GNU_SOURCE
#include <dlfcn.h>

typedef void *(*ds_dlopen_fn)(const char *file, int flags);

void *dlopen(const char *file, int flags) {
    static ds_dlopen_fn next = 0;
    if (next == 0) next = (ds_dlopen_fn)dlsym(RTLD_NEXT, "dlopen");
    return next(file, flags & ~RTLD_DEEPBIND);
}
