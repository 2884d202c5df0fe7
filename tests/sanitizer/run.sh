#!/usr/bin/env bash
# The native fuzz battery, the fast stage and the native loop under AddressSanitizer and
# UBSan, then the loop's thread under ThreadSanitizer (issues 18, 20; CI's sanitizer step).
#
# Usage (from a checkout with the project installed in .venv):
#     bash tests/sanitizer/run.sh [extra pytest arguments]
# Environment: PYTHON (default .venv/bin/python), CC (default gcc),
#     DELAYSHIELD_FUZZ_RECORD (where the battery writes one JSON line per case; default a
#     temporary file, printed at the end).
#
# Every delayshield library of the run is built with -fsanitize=address,undefined
# (DELAYSHIELD_SANITIZE, a separate cache key and signature); CPython, NumPy and CasADi are
# not instrumented, so the sanitizer runtimes are preloaded, after a small shim that clears
# RTLD_DEEPBIND from dlopen (CasADi opens IPOPT with it, which ASan refuses). Options:
#   detect_leaks=0            CPython and CasADi keep memory until exit on purpose
#   verify_asan_link_order=0  the shim is preloaded before the ASan runtime
#   abort_on_error=1, UBSan halt_on_error=1: the first report ends the run (non-zero exit)
# pytest captures sys.stdout/stderr only (--capture=sys): a report on fd 2 is never lost.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PYTHON:-.venv/bin/python}
CC_BIN=${CC:-gcc}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
asan=$("$CC_BIN" -print-file-name=libasan.so)
ubsan=$("$CC_BIN" -print-file-name=libubsan.so)
for lib in "$asan" "$ubsan"; do
    if [ ! -e "$lib" ]; then
        echo "sanitizer runtime $lib not found (Debian: libasan8, libubsan1)" >&2
        exit 2
    fi
done
"$CC_BIN" -shared -fPIC -O2 -o "$work/libno_deepbind.so" tests/sanitizer/no_deepbind.c -ldl
record=${DELAYSHIELD_FUZZ_RECORD:-$work/battery.jsonl}
: > "$record"
set +e
env LD_PRELOAD="$work/libno_deepbind.so $asan $ubsan" \
    ASAN_OPTIONS=detect_leaks=0:abort_on_error=1:verify_asan_link_order=0 \
    UBSAN_OPTIONS=halt_on_error=1:abort_on_error=1:print_stacktrace=1 \
    DELAYSHIELD_SANITIZE=address,undefined DELAYSHIELD_FUZZ=1 \
    DELAYSHIELD_FUZZ_RECORD="$record" \
    "$PY" -X faulthandler -m pytest -p no:xdist -p no:cacheprovider -q --capture=sys \
    tests/test_native_fuzz.py tests/test_native_caller.py \
    tests/test_runtime_native_stage.py tests/test_runtime_native_loop.py "$@"
status=$?
# the native loop's thread against a writer and a reader under ThreadSanitizer (a separate
# process: TSan and ASan do not mix); tests/sanitizer/loop_tsan.c
if [ "$status" -eq 0 ]; then
    DELAYSHIELD_TSAN=1 TSAN_OPTIONS=halt_on_error=1 "$PY" -m pytest -p no:xdist \
        -p no:cacheprovider -q tests/test_runtime_native_loop.py -k thread_sanitizer
    status=$?
fi
set -e
echo "-- native fuzz battery under ASan/UBSan: $(wc -l < "$record") recorded cases"
cat "$record"
if [ "$status" -ge 128 ]; then
    echo "the run died from signal $((status - 128)): a native bug (see the report above)" >&2
fi
exit "$status"
