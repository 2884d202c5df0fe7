/*
 * Replay a recorded fast-stage trace through the exported C fast stage.
 *
 * Reads the text of delayshield.runtime.trace.FastTrace.to_text() on stdin, loads Step 2's
 * chain (ds_fast_load), then for every recorded instant k releases slot k, offers the
 * recorded proposals and steps at the recorded state, clock time and duration. Prints one
 * line per instant: the release record then the step record (ds_fast_config.h names their
 * fields), every number as a C99 hexadecimal float (exact), or "status S" when a step
 * fails (and stops).
 *
 * Build with the exported sources:  cc -std=c99 -O2 -Wall -Werror -o replay replay.c *.c -lm
 */
#include <stdio.h>
#include <stdlib.h>

#include "ds_fast_stage.h"

static ds_capsule stage; /* all of the fast stage's memory, static */

static int read_doubles(double *v, int n) {
    int i;
    for (i = 0; i < n; ++i)
        if (scanf("%lf", &v[i]) != 1) return 0;
    return 1;
}

static void print_doubles(const double *v, int n) {
    int i;
    for (i = 0; i < n; ++i) printf(i ? " %a" : "%a", v[i]);
}

int main(void) {
    int n_x, n_u, tau_s, backups, steps, offers, certified, i, k, status;
    double period, t0;
    double inputs[(DS_FAST_TAU + DS_FAST_BACKUPS) * DS_NU], held[DS_NU], x[DS_NX];
    int backup_certified[DS_FAST_BACKUPS > 0 ? DS_FAST_BACKUPS : 1];
    double rel[DS_REL_SIZE], rec[DS_REC_SIZE];
    static double plan[DS_FAST_PLAN * DS_NU];
    if (scanf("%d %d %d %d %d %d", &n_x, &n_u, &tau_s, &backups, &steps, &offers) != 6 ||
        n_x != DS_NX || n_u != DS_NU || tau_s != DS_FAST_TAU || backups != DS_FAST_BACKUPS) {
        fprintf(stderr, "the trace does not match this build\n");
        return 2;
    }
    if (!read_doubles(&period, 1) || !read_doubles(&t0, 1) || scanf("%d", &certified) != 1)
        return 2;
    for (i = 0; i < DS_FAST_TAU + DS_FAST_BACKUPS; ++i) {
        int flag;
        if (scanf("%d", &flag) != 1 || !read_doubles(inputs + i * DS_NU, DS_NU)) return 2;
        if (i >= DS_FAST_TAU) backup_certified[i - DS_FAST_TAU] = flag;
    }
    if (!read_doubles(held, DS_NU)) return 2;
    if (ds_init(&stage) != DS_OK) return 3;
    if (ds_fast_load(&stage, period, inputs, certified, backup_certified, held) != DS_OK ||
        ds_fast_start(&stage, t0) != DS_OK)
        return 3;
    for (k = 0; k < steps; ++k) {
        int n_offers, o;
        double now, duration;
        if (scanf("%d", &n_offers) != 1 || !read_doubles(&now, 1) ||
            !read_doubles(&duration, 1) || !read_doubles(x, DS_NX))
            return 2;
        status = ds_fast_release(&stage, k, rel);
        if (status != DS_OK) {
            printf("status %d\n", status);
            return 0;
        }
        for (o = 0; o < n_offers; ++o) {
            long long slot, start;
            int rows;
            if (scanf("%lld %lld %d", &slot, &start, &rows) != 3 || rows > DS_FAST_PLAN)
                return 2;
            if (!read_doubles(plan, rows * DS_NU)) return 2;
            ds_fast_offer(&stage, slot, start, rows, plan);
        }
        status = ds_fast_step(&stage, k, x, now, duration, 0.0, rec);
        if (status != DS_OK) {
            printf("status %d\n", status);
            return 0;
        }
        print_doubles(rel, DS_REL_SIZE);
        printf(" ");
        print_doubles(rec, DS_REC_SIZE);
        printf("\n");
    }
    ds_deinit(&stage);
    return 0;
}
