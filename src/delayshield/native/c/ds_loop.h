/*
 * delayshield: the native real-time loop. A POSIX thread runs the fast stage (ds_fast.c) at
 * absolute deadlines t0 + k T (clock_nanosleep, TIMER_ABSTIME, CLOCK_MONOTONIC), outside any
 * interpreter lock. Each instant it
 *   1. reads the latest measured state from a single-writer slot (ds_loop_write_state),
 *   2. releases slot k: publishes the command (ds_loop_command) and calls the actuator
 *      callback (ds_loop_set_apply) in this thread, at the instant: never on arrival,
 *   3. takes the proposals queued since the last instant (ds_loop_offer),
 *   4. steps the fast stage when the state is fresh: measured at most one period before the
 *      deadline; a staler state (or none) means no commit, so slot k + tau_s releases its
 *      certified backup or holds the last value, flagged: never a guess,
 *   5. pushes a record (the loop's fields, the release, the step, the inputs planned for the
 *      next slots) into a ring that the caller drains (ds_loop_read).
 *
 * Every buffer shared with the caller has one writer: the state and command slots are
 * triple buffers, the proposal inbox and the record ring single-producer single-consumer
 * rings, all with acquire/release atomics (GCC/Clang __atomic builtins, C99). Real-time
 * scheduling (SCHED_FIFO) and memory locking (mlockall(MCL_CURRENT)) are tried when asked
 * for and reported (ds_loop_info), never required.
 *
 * Stepped mode (for tests and virtual time): the thread waits for ds_loop_advance(k, now,
 * duration) instead of the clock, runs instant k with that clock time and fast-stage
 * duration, and ds_loop_advance returns when the instant is done.
 *
 *   ds_loop *loop;
 *   ds_loop_config cfg = {T, steps, 0, 1, 80, 1, 2 * T};
 *   ds_loop_create(&loop, &cfg);
 *   ds_fast_init(ds_loop_stage(loop), T, x0, u0);      Step 2 on the loop's own capsule
 *   ds_loop_start(loop);                                 t0 = now + cfg.start_delay
 *   ... ds_loop_write_state(loop, x, ds_fast_now()); ds_loop_offer(...); ds_loop_read(...)
 *   ds_loop_stop(loop); ds_loop_free(loop);
 */
#ifndef DS_LOOP_H
#define DS_LOOP_H

#include "ds_fast_stage.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct ds_loop ds_loop;

typedef struct ds_loop_config {
    double period;      /* T, seconds */
    long long steps;    /* instants to run (0: until ds_loop_stop) */
    int stepped;        /* 1: wait for ds_loop_advance instead of the clock */
    int realtime;       /* 1: ask for SCHED_FIFO at `priority` (granted or not: ds_loop_info) */
    int priority;
    int lock_memory;    /* 1: ask for mlockall(MCL_CURRENT) */
    double start_delay; /* t0 = CLOCK_MONOTONIC at ds_loop_start + start_delay (stepped: t0) */
} ds_loop_config;

/* What the loop is and was (ds_loop_info). */
typedef struct ds_loop_status {
    int running;          /* the thread is alive */
    int stop_reason;      /* 0 running, 1 steps done, 2 stopped, 3 a step failed */
    int step_status;      /* the failing step's status (stop_reason 3) */
    int sched_fifo;       /* SCHED_FIFO was granted */
    int memory_locked;    /* mlockall succeeded */
    long long instants;   /* instants run */
    long long dropped;    /* records lost to a full ring (the caller did not drain it) */
    long long rejected;   /* offers refused by a full inbox */
    double t0;
} ds_loop_status;

int ds_loop_create(ds_loop **out, const ds_loop_config *cfg);
void ds_loop_free(ds_loop *l);                 /* stops the thread first */
ds_capsule *ds_loop_stage(ds_loop *l);         /* load Step 2 here before ds_loop_start */
int ds_loop_set_apply(ds_loop *l, ds_fast_apply_fn apply, void *ctx); /* before start */
/* Simulate the plant with the model inside the loop (benchmarks, tests): each release
 * steps x <- f(x, u) in the thread and writes x to the state slot, stamped at once; the
 * thread is then the state's one writer (do not call ds_loop_write_state). Before start. */
int ds_loop_set_model_plant(ds_loop *l, const double *x0);
int ds_loop_start(ds_loop *l);                 /* t0 = ds_fast_now() + start_delay */
int ds_loop_start_at(ds_loop *l, double t0);   /* an explicit time origin */
int ds_loop_stop(ds_loop *l);                  /* ask the thread to stop, and join it */
int ds_loop_info(ds_loop *l, ds_loop_status *status);

/* The measured state (DS_NX) and its measurement time (CLOCK_MONOTONIC seconds, or the
 * stepped clock's): one writer. */
int ds_loop_write_state(ds_loop *l, const double *x, double stamp);
/* Queue a plan (rows x DS_NU, row-major) for slots slot .. slot + rows - 1 from a
 * computation started at instant `start`: one writer. DS_NO_MEMORY when the inbox is full. */
int ds_loop_offer(ds_loop *l, long long slot, long long start, int rows, const double *plan);
/* The latest released command (a release record, DS_REL_SIZE); 0 before the first. */
int ds_loop_command(ds_loop *l, double *rel);
/* Move up to `max` records (DS_LOOP_ENTRY doubles each) into out; returns how many. */
int ds_loop_read(ds_loop *l, double *out, int max);
/* Stepped mode: run instant k at clock time `now` with fast-stage duration `duration` (< 0:
 * measured); returns when it is done (DS_BAD_ARGUMENT when k is not the next instant or the
 * loop is not stepped and running). */
int ds_loop_advance(ds_loop *l, long long k, double now, double duration);

#ifdef __cplusplus
}
#endif

#endif
