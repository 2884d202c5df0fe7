/*
 * delayshield native runtime, the real-time loop (see ds_loop.h): a POSIX thread that runs
 * the fast stage at absolute deadlines, fed through single-writer buffers.
 *
 * Shared buffers and their one writer each:
 *   state    triple buffer, written by the caller (ds_loop_write_state), read by the thread
 *   command  triple buffer, written by the thread (each release), read by the caller
 *   inbox    SPSC ring of plan entries, caller -> thread
 *   records  SPSC ring of per-instant records, thread -> caller
 * A triple buffer never lets both sides touch the same copy: the writer fills its own copy
 * and swaps it with the shared middle one (atomic exchange, acquire-release, with a "fresh"
 * bit); the reader swaps the middle copy for its own when the bit is set. The rings publish
 * an entry by a release store of the head after writing it; the reader loads the head with
 * acquire. Counters and flags are __atomic builtins (GCC, Clang), so this file is C99.
 */
#define _POSIX_C_SOURCE 200112L
#include <errno.h>
#include <limits.h>
#include <pthread.h>
#include <sched.h>
#include <stdlib.h>
#include <sys/mman.h>
#include <time.h>

#include "ds_loop.h"

#define DS_ACQ __ATOMIC_ACQUIRE
#define DS_REL __ATOMIC_RELEASE
#define DS_RLX __ATOMIC_RELAXED
#define DS_AR __ATOMIC_ACQ_REL
#define DS_FRESH 4u
#define DS_STATE_LEN (DS_NX + 1) /* x, stamp */
#define DS_INBOX_LEN (3 + DS_NU) /* slot, start, index, u */
#define DS_SLEEP_CHUNK 0.02      /* seconds: a stop request is seen within this */

struct ds_loop {
    ds_capsule stage;
    ds_loop_config cfg;
    double t0;
    pthread_t thread;
    int started, joined;
    ds_fast_apply_fn apply;
    void *apply_ctx;
    int model_plant;
    double plant_x[DS_NX], plant_xn[DS_NX];
    /* state triple buffer: copies 0-2; middle index (| DS_FRESH), writer's and reader's */
    double state[3][DS_STATE_LEN];
    unsigned state_mid, state_back, state_front;
    int have_state;
    /* command triple buffer */
    double command[3][DS_REL_SIZE];
    unsigned cmd_mid, cmd_back, cmd_front;
    int have_command;
    /* the rings (power-of-two sizes; head written by the producer, tail by the consumer) */
    double inbox[DS_LOOP_INBOX_SIZE][DS_INBOX_LEN];
    unsigned long long inbox_head, inbox_tail;
    double ring[DS_LOOP_RING_SIZE][DS_LOOP_ENTRY];
    unsigned long long ring_head, ring_tail;
    /* status (atomics) */
    int running, stop, stop_reason, step_status, sched_fifo, memory_locked;
    long long instants, dropped, rejected;
    /* stepped mode */
    pthread_mutex_t mutex;
    pthread_cond_t cond;
    long long request_k, done_k;
    double request_now, request_duration;
    double entry[DS_LOOP_ENTRY]; /* the thread's record under construction */
};

/* ---- time ---- */

static struct timespec ds_timespec(double t) {
    struct timespec ts;
    double s = t < 0.0 ? 0.0 : t;
    ts.tv_sec = (time_t)s;
    ts.tv_nsec = (long)((s - (double)ts.tv_sec) * 1e9);
    if (ts.tv_nsec >= 1000000000L) {
        ts.tv_sec += 1;
        ts.tv_nsec -= 1000000000L;
    }
    return ts;
}

/* Sleep to the absolute deadline t in chunks (a stop request is seen); 0 if stopped. */
static int ds_sleep_until(ds_loop *l, double t) {
    for (;;) {
        double now = ds_fast_now(), until;
        struct timespec ts;
        if (__atomic_load_n(&l->stop, DS_ACQ)) return 0;
        if (now >= t) return 1;
        until = t - now > DS_SLEEP_CHUNK ? now + DS_SLEEP_CHUNK : t;
        ts = ds_timespec(until);
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
        }
    }
}

/* ---- triple buffers ---- */

static void ds_tb_publish(unsigned *mid, unsigned *back) {
    *back = __atomic_exchange_n(mid, *back | DS_FRESH, DS_AR) & 3u;
}

static int ds_tb_take(unsigned *mid, unsigned *front) {
    if (!(__atomic_load_n(mid, DS_RLX) & DS_FRESH)) return 0;
    *front = __atomic_exchange_n(mid, *front, DS_AR) & 3u;
    return 1;
}

/* ---- life cycle ---- */

int ds_loop_create(ds_loop **out, const ds_loop_config *cfg) {
    ds_loop *l;
    int status;
    if (out == NULL || cfg == NULL || !(cfg->period > 0.0) || cfg->steps < 0 ||
        !(cfg->start_delay >= 0.0))
        return DS_BAD_ARGUMENT;
    *out = NULL;
    l = (ds_loop *)calloc(1, sizeof *l);
    if (l == NULL) return DS_NO_MEMORY;
    status = ds_init(&l->stage);
    if (status != DS_OK) {
        free(l);
        return status;
    }
    l->cfg = *cfg;
    l->state_mid = 0;
    l->state_back = 1;
    l->state_front = 2;
    l->cmd_mid = 0;
    l->cmd_back = 1;
    l->cmd_front = 2;
    l->request_k = -1;
    l->done_k = -1;
    pthread_mutex_init(&l->mutex, NULL);
    pthread_cond_init(&l->cond, NULL);
    *out = l;
    return DS_OK;
}

void ds_loop_free(ds_loop *l) {
    if (l == NULL) return;
    ds_loop_stop(l);
    pthread_mutex_destroy(&l->mutex);
    pthread_cond_destroy(&l->cond);
    ds_deinit(&l->stage);
    free(l);
}

ds_capsule *ds_loop_stage(ds_loop *l) { return l == NULL ? NULL : &l->stage; }

int ds_loop_set_apply(ds_loop *l, ds_fast_apply_fn apply, void *ctx) {
    if (l == NULL || l->started) return DS_BAD_ARGUMENT;
    l->apply = apply;
    l->apply_ctx = ctx;
    return DS_OK;
}

int ds_loop_set_model_plant(ds_loop *l, const double *x0) {
    if (l == NULL || x0 == NULL || l->started || !ds_all_finite(x0, DS_NX))
        return DS_BAD_ARGUMENT;
    memcpy(l->plant_x, x0, sizeof(double) * DS_NX);
    l->model_plant = 1;
    return ds_loop_write_state(l, x0, l->cfg.stepped ? 0.0 : ds_fast_now());
}

/* The model plant: apply u for one period, measure the next state (in the thread). */
static void ds_model_plant_apply(ds_loop *l, const double *u, double wake) {
    ds_capsule *c = &l->stage;
    c->failed = 0;
    DS_EVAL2(c, ds_f, l->plant_x, u, l->plant_xn);
    memcpy(l->plant_x, l->plant_xn, sizeof(double) * DS_NX);
    ds_loop_write_state(l, l->plant_x, l->cfg.stepped ? wake : ds_fast_now());
}

/* ---- the caller's side ---- */

int ds_loop_write_state(ds_loop *l, const double *x, double stamp) {
    double *copy;
    if (l == NULL || x == NULL) return DS_BAD_ARGUMENT;
    copy = l->state[l->state_back];
    memcpy(copy, x, sizeof(double) * DS_NX);
    copy[DS_NX] = stamp;
    ds_tb_publish(&l->state_mid, &l->state_back);
    return DS_OK;
}

int ds_loop_offer(ds_loop *l, long long slot, long long start, int rows, const double *plan) {
    unsigned long long head, tail;
    int i;
    if (l == NULL || plan == NULL || rows < 1) return DS_BAD_ARGUMENT;
    head = __atomic_load_n(&l->inbox_head, DS_RLX);
    tail = __atomic_load_n(&l->inbox_tail, DS_ACQ);
    if (head - tail + (unsigned long long)rows > DS_LOOP_INBOX_SIZE) {
        __atomic_fetch_add(&l->rejected, 1, DS_RLX);
        return DS_NO_MEMORY;
    }
    for (i = 0; i < rows; ++i) {
        double *e = l->inbox[(head + (unsigned long long)i) & (DS_LOOP_INBOX_SIZE - 1)];
        e[0] = (double)(slot + i);
        e[1] = (double)start;
        e[2] = (double)i;
        memcpy(e + 3, plan + i * DS_NU, sizeof(double) * DS_NU);
    }
    __atomic_store_n(&l->inbox_head, head + (unsigned long long)rows, DS_REL);
    return DS_OK;
}

int ds_loop_command(ds_loop *l, double *rel) {
    if (l == NULL || rel == NULL) return 0;
    ds_tb_take(&l->cmd_mid, &l->cmd_front);
    if (!__atomic_load_n(&l->have_command, DS_ACQ)) return 0;
    memcpy(rel, l->command[l->cmd_front], sizeof(double) * DS_REL_SIZE);
    return 1;
}

int ds_loop_read(ds_loop *l, double *out, int max) {
    unsigned long long head, tail;
    int n = 0;
    if (l == NULL || out == NULL || max < 0) return 0;
    tail = __atomic_load_n(&l->ring_tail, DS_RLX);
    head = __atomic_load_n(&l->ring_head, DS_ACQ);
    while (tail != head && n < max) {
        memcpy(out + (size_t)n * DS_LOOP_ENTRY, l->ring[tail & (DS_LOOP_RING_SIZE - 1)],
               sizeof(double) * DS_LOOP_ENTRY);
        ++tail;
        ++n;
    }
    __atomic_store_n(&l->ring_tail, tail, DS_REL);
    return n;
}

int ds_loop_info(ds_loop *l, ds_loop_status *s) {
    if (l == NULL || s == NULL) return DS_BAD_ARGUMENT;
    s->running = __atomic_load_n(&l->running, DS_ACQ);
    s->stop_reason = __atomic_load_n(&l->stop_reason, DS_ACQ);
    s->step_status = __atomic_load_n(&l->step_status, DS_ACQ);
    s->sched_fifo = __atomic_load_n(&l->sched_fifo, DS_ACQ);
    s->memory_locked = __atomic_load_n(&l->memory_locked, DS_ACQ);
    s->instants = __atomic_load_n(&l->instants, DS_ACQ);
    s->dropped = __atomic_load_n(&l->dropped, DS_ACQ);
    s->rejected = __atomic_load_n(&l->rejected, DS_ACQ);
    s->t0 = l->t0;
    return DS_OK;
}

/* ---- the thread ---- */

static void ds_loop_push(ds_loop *l, const double *entry) {
    unsigned long long head = __atomic_load_n(&l->ring_head, DS_RLX);
    unsigned long long tail = __atomic_load_n(&l->ring_tail, DS_ACQ);
    if (head - tail >= DS_LOOP_RING_SIZE) {
        __atomic_fetch_add(&l->dropped, 1, DS_RLX);
        return;
    }
    memcpy(l->ring[head & (DS_LOOP_RING_SIZE - 1)], entry, sizeof(double) * DS_LOOP_ENTRY);
    __atomic_store_n(&l->ring_head, head + 1, DS_REL);
}

static void ds_loop_drain_inbox(ds_loop *l) {
    unsigned long long tail = __atomic_load_n(&l->inbox_tail, DS_RLX);
    unsigned long long head = __atomic_load_n(&l->inbox_head, DS_ACQ);
    while (tail != head) {
        const double *e = l->inbox[tail & (DS_LOOP_INBOX_SIZE - 1)];
        ds_fast_offer_entry(&l->stage, (long long)e[0], (long long)e[1], (int)e[2], e + 3);
        ++tail;
    }
    __atomic_store_n(&l->inbox_tail, tail, DS_REL);
}

/* One instant: returns 0 when the loop must stop (a step failed). */
static int ds_loop_instant(ds_loop *l, long long k, double deadline, double wake,
                           double duration) {
    double *entry = l->entry, *rel = entry + DS_LOOP_RELEASE, *rec = entry + DS_LOOP_STEP;
    const double *x = NULL;
    double age = INFINITY, period = l->cfg.period;
    int status, flags = 0, i;
    for (i = 0; i < DS_LOOP_ENTRY; ++i) entry[i] = NAN;
    entry[DS_LOOP_LATENESS] = wake - deadline;
    /* 1. the latest measured state */
    if (ds_tb_take(&l->state_mid, &l->state_front)) l->have_state = 1;
    if (l->have_state) {
        x = l->state[l->state_front];
        age = deadline - x[DS_NX];
        memcpy(entry + DS_LOOP_STATE, x, sizeof(double) * DS_NX);
    }
    entry[DS_LOOP_STATE_AGE] = age;
    /* 2. release slot k: the command, then the actuator, at once */
    status = ds_fast_release(&l->stage, k, rel);
    if (status != DS_OK) {
        entry[DS_LOOP_STEP_STATUS] = status;
        entry[DS_LOOP_FLAGS] = 4;
        ds_loop_push(l, entry);
        __atomic_store_n(&l->step_status, status, DS_REL);
        return 0;
    }
    memcpy(l->command[l->cmd_back], rel, sizeof(double) * DS_REL_SIZE);
    ds_tb_publish(&l->cmd_mid, &l->cmd_back);
    __atomic_store_n(&l->have_command, 1, DS_REL);
    if (l->apply != NULL) l->apply(l->apply_ctx, k, rel + DS_REL_U, rel[DS_REL_CERTIFIED] != 0.0);
    if (l->model_plant) ds_model_plant_apply(l, rel + DS_REL_U, wake);
    /* 3. the proposals that arrived */
    ds_loop_drain_inbox(l);
    /* 4. the fast stage, on a fresh state only */
    rec[DS_REC_INSTANT] = (double)k;
    rec[DS_REC_SLOT] = (double)(k + DS_FAST_TAU);
    /* fresh: measured at most one period before the deadline (1 ns for the clock's
     * round-off: a state stamped at the previous deadline is one period old) */
    if (x != NULL && age <= period + 1e-9) {
        flags |= 1;
        status = ds_fast_step(&l->stage, k, x, wake, duration, 0.0, rec);
        entry[DS_LOOP_STEP_STATUS] = status;
        if (status != DS_OK) flags |= 4;
    } else {
        flags |= 2;
        status = DS_OK;
        entry[DS_LOOP_STEP_STATUS] = DS_OK;
    }
    /* 5. the inputs planned for the slots from k + tau_s on (for the caller's slow stage) */
    for (i = 0; i < DS_LOOP_PLAN; ++i)
        ds_fast_planned(&l->stage, k + DS_FAST_TAU + i, entry + DS_LOOP_PLANNED + i * DS_NU);
    entry[DS_LOOP_FLAGS] = flags;
    ds_loop_push(l, entry);
    if (status != DS_OK) {
        __atomic_store_n(&l->step_status, status, DS_REL);
        return 0;
    }
    return 1;
}

static int ds_wait_request(ds_loop *l, long long k, double *now, double *duration) {
    int ok;
    pthread_mutex_lock(&l->mutex);
    while (l->request_k < k && !__atomic_load_n(&l->stop, DS_ACQ))
        pthread_cond_wait(&l->cond, &l->mutex);
    ok = l->request_k >= k;
    *now = l->request_now;
    *duration = l->request_duration;
    pthread_mutex_unlock(&l->mutex);
    return ok;
}

static void ds_signal_done(ds_loop *l, long long k) {
    pthread_mutex_lock(&l->mutex);
    l->done_k = k;
    pthread_cond_broadcast(&l->cond);
    pthread_mutex_unlock(&l->mutex);
}

static void *ds_loop_main(void *arg) {
    ds_loop *l = (ds_loop *)arg;
    long long k;
    int reason = 1, last = 0;
    for (k = 0; l->cfg.steps == 0 || k < l->cfg.steps; ++k) {
        double deadline = l->t0 + (double)k * l->cfg.period, wake, duration = -1.0;
        int go;
        if (l->cfg.stepped) {
            if (!ds_wait_request(l, k, &wake, &duration)) {
                reason = 2;
                break;
            }
        } else {
            if (!ds_sleep_until(l, deadline)) {
                reason = 2;
                break;
            }
            wake = ds_fast_now();
        }
        go = ds_loop_instant(l, k, deadline, wake, duration);
        __atomic_store_n(&l->instants, k + 1, DS_REL);
        last = !go || (l->cfg.steps != 0 && k + 1 >= l->cfg.steps);
        if (last) { /* before the hand-back: a stepped caller reads the outcome at once */
            reason = go ? 1 : 3;
            __atomic_store_n(&l->stop_reason, reason, DS_REL);
            __atomic_store_n(&l->running, 0, DS_REL);
        }
        if (l->cfg.stepped) ds_signal_done(l, k);
        if (last) break;
    }
    __atomic_store_n(&l->stop_reason, reason, DS_REL);
    __atomic_store_n(&l->running, 0, DS_REL);
    ds_signal_done(l, LLONG_MAX); /* wakes a waiting ds_loop_advance */
    return NULL;
}

static int ds_loop_spawn(ds_loop *l) {
    pthread_attr_t attr;
    int err = -1;
    if (l->cfg.lock_memory && !l->cfg.stepped)
        __atomic_store_n(&l->memory_locked, mlockall(MCL_CURRENT) == 0, DS_REL);
    if (l->cfg.realtime && !l->cfg.stepped) {
        struct sched_param sp;
        memset(&sp, 0, sizeof sp);
        sp.sched_priority = l->cfg.priority;
        pthread_attr_init(&attr);
        if (pthread_attr_setinheritsched(&attr, PTHREAD_EXPLICIT_SCHED) == 0 &&
            pthread_attr_setschedpolicy(&attr, SCHED_FIFO) == 0 &&
            pthread_attr_setschedparam(&attr, &sp) == 0)
            err = pthread_create(&l->thread, &attr, ds_loop_main, l);
        pthread_attr_destroy(&attr);
        if (err == 0) __atomic_store_n(&l->sched_fifo, 1, DS_REL);
    }
    if (err != 0) err = pthread_create(&l->thread, NULL, ds_loop_main, l); /* not permitted */
    return err;
}

int ds_loop_start_at(ds_loop *l, double t0) {
    if (l == NULL || l->started || !isfinite(t0)) return DS_BAD_ARGUMENT;
    if (ds_fast_start(&l->stage, t0) != DS_OK) return DS_BAD_ARGUMENT; /* Step 2 first */
    l->t0 = t0;
    l->started = 1;
    __atomic_store_n(&l->running, 1, DS_REL);
    if (ds_loop_spawn(l) != 0) {
        __atomic_store_n(&l->running, 0, DS_REL);
        l->started = 0;
        return DS_NO_MEMORY;
    }
    return DS_OK;
}

int ds_loop_start(ds_loop *l) {
    if (l == NULL) return DS_BAD_ARGUMENT;
    return ds_loop_start_at(l, l->cfg.stepped ? 0.0 : ds_fast_now() + l->cfg.start_delay);
}

int ds_loop_stop(ds_loop *l) {
    if (l == NULL) return DS_BAD_ARGUMENT;
    if (!l->started || l->joined) return DS_OK;
    pthread_mutex_lock(&l->mutex);
    __atomic_store_n(&l->stop, 1, DS_REL);
    pthread_cond_broadcast(&l->cond);
    pthread_mutex_unlock(&l->mutex);
    pthread_join(l->thread, NULL);
    l->joined = 1;
    return DS_OK;
}

int ds_loop_advance(ds_loop *l, long long k, double now, double duration) {
    int ok;
    if (l == NULL || !l->cfg.stepped || !l->started) return DS_BAD_ARGUMENT;
    pthread_mutex_lock(&l->mutex);
    if (k != l->request_k + 1 || !__atomic_load_n(&l->running, DS_ACQ)) {
        pthread_mutex_unlock(&l->mutex);
        return DS_BAD_ARGUMENT;
    }
    l->request_now = now;
    l->request_duration = duration;
    l->request_k = k;
    pthread_cond_broadcast(&l->cond);
    while (l->done_k < k) pthread_cond_wait(&l->cond, &l->mutex);
    ok = l->done_k == k || __atomic_load_n(&l->instants, DS_ACQ) > k;
    pthread_mutex_unlock(&l->mutex);
    return ok ? DS_OK : DS_BAD_ARGUMENT;
}
