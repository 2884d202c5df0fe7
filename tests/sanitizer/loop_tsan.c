/*
 * The native loop under ThreadSanitizer: its thread against a writer and a reader.
 *
 * Built by tests/test_runtime_native_loop.py (test_loop_under_thread_sanitizer, opt-in:
 * DELAYSHIELD_TSAN=1) with the exported sources of a fast stage with the loop and
 * -fsanitize=thread. The main thread writes states and offers proposals while the loop's
 * thread runs at T = 1 ms on the real clock and a reader thread drains the records and the
 * command; the stepped mode then runs the same instants through ds_loop_advance. Any data
 * race is a ThreadSanitizer report (non-zero exit). Prints "ok R D I": the records read, the
 * records the ring dropped (a reader that fell behind on a loaded machine) and the instants
 * run; R + D = I, whatever the timing.
 */
#define _POSIX_C_SOURCE 200112L
#include <pthread.h>
#include <stdio.h>
#include <time.h>

#include "ds_loop.h"

static volatile int reader_stop = 0;
static long long records = 0;
static long long dropped = 0, instants = 0;

static void *reader(void *arg) {
    ds_loop *l = (ds_loop *)arg;
    static double out[64 * DS_LOOP_ENTRY];
    double rel[DS_REL_SIZE];
    while (!__atomic_load_n(&reader_stop, __ATOMIC_ACQUIRE)) {
        struct timespec ts = {0, 300000};
        records += ds_loop_read(l, out, 64);
        ds_loop_command(l, rel);
        nanosleep(&ts, NULL);
    }
    {   /* drain what is left, 64 at a time (a reader behind by more than 64 records) */
        long long n;
        while ((n = ds_loop_read(l, out, 64)) > 0) records += n;
    }
    return NULL;
}

static int run(int stepped) {
    ds_loop *l;
    ds_loop_config cfg = {0.001, 400, 0, 0, 0, 0, 0.002};
    double x[DS_NX] = {0}, u[DS_NU] = {0}, inputs[(DS_FAST_TAU + DS_FAST_BACKUPS) * DS_NU] = {0};
    int flags[DS_FAST_BACKUPS > 0 ? DS_FAST_BACKUPS : 1] = {1};
    pthread_t rd;
    long long k;
    int i;
    cfg.stepped = stepped;
    x[0] = -3.0;
    for (i = 0; i < DS_FAST_BACKUPS; ++i) flags[i] = 1;
    if (ds_loop_create(&l, &cfg) != DS_OK) return 1;
    if (ds_fast_load(ds_loop_stage(l), cfg.period, inputs, 1, flags, u) != DS_OK) return 2;
    if (ds_loop_start(l) != DS_OK) return 3;
    pthread_create(&rd, NULL, reader, l);
    for (k = 0; k < cfg.steps; ++k) {
        struct timespec ts = {0, 500000};
        double now = stepped ? k * cfg.period : ds_fast_now();
        ds_loop_write_state(l, x, now);
        ds_loop_offer(l, k + DS_FAST_TAU + 1, k, 1, u);
        if (stepped) {
            if (ds_loop_advance(l, k, now, -1.0) != DS_OK) return 4;
        } else {
            nanosleep(&ts, NULL);
        }
    }
    if (!stepped) {
        ds_loop_status s;
        do {
            struct timespec ts = {0, 2000000};
            nanosleep(&ts, NULL);
            ds_loop_info(l, &s);
        } while (s.running);
    }
    ds_loop_stop(l);
    __atomic_store_n(&reader_stop, 1, __ATOMIC_RELEASE);
    pthread_join(rd, NULL);
    __atomic_store_n(&reader_stop, 0, __ATOMIC_RELEASE);
    {
        ds_loop_status s;
        ds_loop_info(l, &s);
        dropped += s.dropped;   /* a slow reader (a loaded machine) loses records: counted */
        instants += s.instants;
    }
    ds_loop_free(l);
    return 0;
}

int main(void) {
    int status = run(0);
    if (status == 0) status = run(1);
    if (status != 0) {
        printf("failed %d\n", status);
        return status;
    }
    printf("ok %lld %lld %lld\n", records, dropped, instants);
    return 0;
}
