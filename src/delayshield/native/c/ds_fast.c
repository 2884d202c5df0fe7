/*
 * delayshield native runtime, the fast stage (see ds_fast_stage.h): the actuator's slots and
 * backups, the proposal table, prediction over the committed slots (eq. 18), the proposal or
 * the backup policy or the held proposal, the shield (eqs. 20-21), the commit with its
 * deadline and the chain of certified backups. The same rules as delayshield.runtime.fast
 * and delayshield.runtime.actuator, operation for operation (a replayed run gives the same
 * bits).
 */
#ifndef DS_FAST_NO_CLOCK
#define _POSIX_C_SOURCE 200112L
#include <time.h>
#endif

#include "ds_fast_stage.h"

#define DS_FAST_MAGIC 0x64734631u /* "dsF1" */
#define DS_RING_MASK (DS_FAST_RING - 1)

int ds_fast_record_size(void) { return DS_REC_SIZE; }
int ds_fast_release_size(void) { return DS_REL_SIZE; }

double ds_fast_now(void) {
#ifdef DS_FAST_NO_CLOCK
    return 0.0;
#else
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
#endif
}

static struct ds_fast_mem *ds_fast_of(ds_capsule *c) {
    if (!ds_valid(c)) return NULL;
    return &c->parts.fast;
}

static struct ds_fast_mem *ds_fast_loaded(ds_capsule *c) {
    struct ds_fast_mem *m = ds_fast_of(c);
    return m != NULL && m->magic == DS_FAST_MAGIC ? m : NULL;
}

static void ds_copy(double *dst, const double *src, int n) {
    memcpy(dst, src, sizeof(double) * (size_t)n);
}

static struct ds_fast_entry *ds_slot_at(struct ds_fast_mem *m, long long s) {
    struct ds_fast_entry *e = &m->slots[s & DS_RING_MASK];
    return e->slot == s ? e : NULL;
}

static struct ds_fast_entry *ds_backup_at(struct ds_fast_mem *m, long long s) {
    struct ds_fast_entry *e = &m->backups[s & DS_RING_MASK];
    return e->slot == s ? e : NULL;
}

static void ds_set(struct ds_fast_entry *ring, long long s, const double *u, int certified,
                   int kind, int mask) {
    struct ds_fast_entry *e = &ring[s & mask];
    e->slot = s;
    e->start = 0;
    e->kind = kind;
    e->certified = certified;
    ds_copy(e->u, u, DS_NU);
}

static void ds_fast_clear(struct ds_fast_mem *m, double period) {
    int i;
    memset(m, 0, sizeof *m);
    for (i = 0; i < DS_FAST_RING; ++i) m->slots[i].slot = m->backups[i].slot = -1;
    for (i = 0; i < DS_FAST_PLAN; ++i) m->proposals[i].slot = -1;
    m->period = period;
    m->next_commit = DS_FAST_TAU;
}

int ds_fast_load(ds_capsule *c, double period, const double *inputs, int certified,
                 const int *backup_certified, const double *held) {
    struct ds_fast_mem *m = ds_fast_of(c);
    int i;
    if (m == NULL || inputs == NULL || held == NULL || !(period > 0.0) ||
        (DS_FAST_BACKUPS > 0 && backup_certified == NULL))
        return DS_BAD_ARGUMENT;
    if (!ds_all_finite(inputs, DS_NU * (DS_FAST_TAU + DS_FAST_BACKUPS)) ||
        !ds_all_finite(held, DS_NU))
        return DS_BAD_NOMINAL;
    {
        double *io = m->io, *rec = m->rec, *rel = m->rel, *offer = m->offer;
        int policy_off = m->policy_off;
        ds_fast_clear(m, period);
        m->io = io;
        m->rec = rec;
        m->rel = rel;
        m->offer = offer;
        m->policy_off = policy_off;
    }
    for (i = 0; i < DS_FAST_TAU; ++i)
        ds_set(m->slots, i, inputs + i * DS_NU, certified != 0, DS_REL_INITIAL, DS_RING_MASK);
    for (i = 0; i < DS_FAST_BACKUPS; ++i)
        ds_set(m->backups, DS_FAST_TAU + i, inputs + (DS_FAST_TAU + i) * DS_NU,
               backup_certified[i] != 0, DS_REL_BACKUP, DS_RING_MASK);
    ds_copy(m->held_u, held, DS_NU);
    m->held_start = -1;
    m->magic = DS_FAST_MAGIC;
    return DS_OK;
}

/* The policy compiled into this build (the backup policy, or the paper mode's nominal) at
 * x into u: 1 when finite. */
#if DS_FAST_POLICY != DS_FAST_POLICY_NONE
static int ds_policy(ds_capsule *c, const double *x, double *u) {
    int i;
    for (i = 0; i < DS_NU; ++i) u[i] = NAN;
    DS_EVAL1(c, ds_nominal, x, u);
    return !c->failed && ds_all_finite(u, DS_NU);
}
#endif

int ds_fast_init(ds_capsule *c, double period, const double *x0, const double *u0) {
    enum { N = DS_FAST_TAU + DS_FAST_BACKUPS };
    double inputs[N * DS_NU], x[DS_NX], xn[DS_NX], uh[DS_NU], filt[DS_FOUT], held[DS_NU];
    double levels = NAN;
    int backup_certified[DS_FAST_BACKUPS > 0 ? DS_FAST_BACKUPS : 1];
    int certified = 1, k;
    if (!ds_valid(c) || x0 == NULL || DS_AUGMENTED) return DS_BAD_ARGUMENT;
    c->failed = 0;
    if (!ds_all_finite(x0, DS_NX)) return DS_BAD_STATE;
    DS_EVAL1(c, ds_levels, x0, &levels);
    if (c->failed) return DS_EVAL_FAILED;
    if (!(levels >= 0.0)) return DS_NOT_IN_SAFE_SET;
    ds_copy(x, x0, DS_NX);
    for (k = 0; k < N; ++k) {
        int status;
#if DS_FAST_POLICY != DS_FAST_POLICY_NONE
        (void)u0;
        if (!ds_policy(c, x, uh)) return c->failed ? DS_EVAL_FAILED : DS_BAD_NOMINAL;
#else
        if (u0 == NULL) return DS_BAD_ARGUMENT;
        ds_copy(uh, u0, DS_NU);
#endif
        status = ds_filter_unchecked(c, x, uh, filt);
        if (status == DS_FALLBACK || status > DS_INFEASIBLE) return status;
        if (status == DS_INFEASIBLE && DS_FAST_RAISE) return DS_INFEASIBLE;
        /* as Python's Step 2: one flag for the whole chain, one per backup */
        if (status == DS_INFEASIBLE) certified = 0;
        if (k >= DS_FAST_TAU) backup_certified[k - DS_FAST_TAU] = status != DS_INFEASIBLE;
        if (k == DS_FAST_TAU - 1) ds_copy(held, uh, DS_NU);
        ds_copy(inputs + k * DS_NU, filt, DS_NU);
        DS_EVAL2(c, ds_f, x, filt, xn);
        if (c->failed) return DS_EVAL_FAILED;
        ds_copy(x, xn, DS_NX);
    }
    return ds_fast_load(c, period, inputs, certified, backup_certified, held);
}

int ds_fast_start(ds_capsule *c, double t0) {
    struct ds_fast_mem *m = ds_fast_loaded(c);
    if (m == NULL || !isfinite(t0)) return DS_BAD_ARGUMENT;
    m->t0 = t0;
    m->started = 1;
    return DS_OK;
}

/* The first slot whose commit has not run (offers for earlier ones are dropped). */
static long long ds_open_slot(const struct ds_fast_mem *m) {
    long long after_release = m->next_release - 1 + DS_FAST_TAU;
    return m->next_commit > after_release ? m->next_commit : after_release;
}

/* One plan entry (the proposal for `slot`, entry `index` of its plan); the plan's first
 * entry becomes the held proposal when its computation is the latest to arrive. */
static void ds_offer_entry(struct ds_fast_mem *m, long long slot, long long start, int index,
                           const double *u) {
    long long open = ds_open_slot(m);
    struct ds_fast_entry *e;
    if (index == 0 && start > m->held_start) {
        ds_copy(m->held_u, u, DS_NU);
        m->held_start = start;
    }
    if (slot < open || slot >= open + DS_FAST_PLAN) return;
    e = &m->proposals[slot % DS_FAST_PLAN];
    if (e->slot != slot || start > e->start) {
        e->slot = slot;
        e->start = start;
        e->kind = index;
        ds_copy(e->u, u, DS_NU);
    }
}

int ds_fast_offer(ds_capsule *c, long long slot, long long start, int rows, const double *plan) {
    struct ds_fast_mem *m = ds_fast_loaded(c);
    int i;
    if (m == NULL || plan == NULL || rows < 1) return DS_BAD_ARGUMENT;
    if (!ds_all_finite(plan, rows * DS_NU)) return DS_BAD_NOMINAL;
    for (i = 0; i < rows; ++i) ds_offer_entry(m, slot + i, start, i, plan + i * DS_NU);
    return DS_OK;
}

int ds_fast_offer_entry(ds_capsule *c, long long slot, long long start, int index,
                        const double *u) {
    struct ds_fast_mem *m = ds_fast_loaded(c);
    if (m == NULL || u == NULL || index < 0) return DS_BAD_ARGUMENT;
    if (!ds_all_finite(u, DS_NU)) return DS_BAD_NOMINAL;
    ds_offer_entry(m, slot, start, index, u);
    return DS_OK;
}

int ds_fast_peek(ds_capsule *c, long long slot, double *u, long long *start, int *index) {
    struct ds_fast_mem *m = ds_fast_loaded(c);
    const struct ds_fast_entry *e;
    if (m == NULL || u == NULL || slot < ds_open_slot(m)) return 0;
    e = &m->proposals[slot % DS_FAST_PLAN];
    if (e->slot != slot) return 0;
    ds_copy(u, e->u, DS_NU);
    if (start != NULL) *start = e->start;
    if (index != NULL) *index = e->kind;
    return 1;
}

static const double *ds_planned_of(struct ds_fast_mem *m, long long slot) {
    long long s;
    for (s = slot; s >= m->next_release; --s) {
        const struct ds_fast_entry *e = ds_slot_at(m, s);
        if (e != NULL) return e->u;
        e = ds_backup_at(m, s);
        if (e != NULL) return e->u;
    }
    return m->have_last ? m->last_u : NULL;
}

int ds_fast_planned(ds_capsule *c, long long slot, double *u) {
    struct ds_fast_mem *m = ds_fast_loaded(c);
    const double *p;
    if (m == NULL || u == NULL || slot < m->next_release) return DS_BAD_ARGUMENT;
    p = ds_planned_of(m, slot);
    if (p == NULL) return DS_BAD_ARGUMENT;
    ds_copy(u, p, DS_NU);
    return DS_OK;
}

int ds_fast_release(ds_capsule *c, long long k, double *rel) {
    struct ds_fast_mem *m = ds_fast_loaded(c);
    struct ds_fast_entry *e, *b;
    if (m == NULL || rel == NULL || k != m->next_release) return DS_BAD_ARGUMENT;
    e = ds_slot_at(m, k);
    b = ds_backup_at(m, k);
    if (e != NULL) {
        ds_copy(rel + DS_REL_U, e->u, DS_NU);
        rel[DS_REL_SOURCE] = e->kind;
        rel[DS_REL_CERTIFIED] = e->certified;
        e->slot = -1;
        if (b != NULL) b->slot = -1;
    } else if (b != NULL) {
        ds_copy(rel + DS_REL_U, b->u, DS_NU);
        rel[DS_REL_SOURCE] = DS_REL_BACKUP;
        rel[DS_REL_CERTIFIED] = b->certified;
        b->slot = -1;
    } else if (m->have_last) {
        ds_copy(rel + DS_REL_U, m->last_u, DS_NU);
        rel[DS_REL_SOURCE] = DS_REL_HELD;
        rel[DS_REL_CERTIFIED] = 0;
    } else {
        return DS_BAD_ARGUMENT;
    }
    rel[DS_REL_SLOT] = (double)k;
    ds_copy(m->last_u, rel + DS_REL_U, DS_NU);
    m->have_last = 1;
    m->next_release = k + 1;
    return DS_OK;
}

#if DS_AUGMENTED && DS_FAST_BACKUPS > 0
#error "the augmented shield state has no backup chain (its shield acts on [x, inputs])"
#endif

/* The backup chain after the accepted commit of slot j (u at xhat); returns the count, or
 * -1 when the backup policy was not finite (the chain so far is kept). */
static int ds_chain(ds_capsule *c, struct ds_fast_mem *m, long long j, const double *xh,
                    const double *u0) {
    double x[DS_NX], xn[DS_NX], u[DS_NU], uh[DS_NU], filt[DS_FOUT];
    int i, status;
    ds_copy(x, xh, DS_NX);
    ds_copy(u, u0, DS_NU);
    for (i = 0; i < DS_FAST_BACKUPS; ++i) {
        DS_EVAL2(c, ds_f, x, u, xn);
        if (c->failed) return i;
        ds_copy(x, xn, DS_NX);
#if DS_FAST_POLICY == DS_FAST_POLICY_FALLBACK
        if (!ds_policy(c, x, uh)) return c->failed ? i : -1;
#else
        ds_copy(uh, u, DS_NU);
#endif
        status = ds_filter_unchecked(c, x, uh, filt);
        if (status > DS_MODIFIED) return i; /* infeasible or uncertified: the chain ends */
        ds_copy(u, filt, DS_NU);
        ds_set(m->backups, j + 1 + i, u, 1, DS_REL_BACKUP, DS_RING_MASK);
    }
    return i;
}

/* Take the proposal for slot j (older ones are dead: their slots are below the open one). */
static const struct ds_fast_entry *ds_take(struct ds_fast_mem *m, long long j) {
    struct ds_fast_entry *e = &m->proposals[j % DS_FAST_PLAN];
    if (e->slot != j) return NULL;
    e->slot = -1;
    return e;
}

/* The inputs of slots k .. k + tau_s - 1 into m->plan: slot k's is the input released last
 * when k has been released (k = next_release - 1), else the one it will release (k =
 * next_release); the later slots' as things stand. */
static int ds_fill_plan(struct ds_fast_mem *m, long long k) {
    int i;
    if (k != m->next_release && k != m->next_release - 1) return DS_BAD_ARGUMENT;
    for (i = 0; i < DS_FAST_TAU; ++i) {
        const double *pu = k + i < m->next_release ? (m->have_last ? m->last_u : NULL)
                                                   : ds_planned_of(m, k + i);
        if (pu == NULL) return DS_BAD_ARGUMENT;
        ds_copy(m->plan + i * DS_NU, pu, DS_NU);
    }
    return DS_OK;
}

/* eq. 18: xhat(k + tau_s) from x and the inputs of slots k .. k + tau_s - 1 (a build for the
 * uncompensated controller predicts over DS_TAU = 0 steps: xhat = x). */
static int ds_fast_predict(ds_capsule *c, struct ds_fast_mem *m, long long k, const double *x,
                           double *xh) {
    int status = ds_fill_plan(m, k);
    if (status != DS_OK) return status;
    if (!ds_all_finite(x, DS_NX)) return DS_BAD_STATE;
    DS_EVAL2(c, ds_predict, x, m->plan, xh);
    if (c->failed) return DS_EVAL_FAILED;
    return ds_all_finite(xh, DS_NX) ? DS_OK : DS_BAD_STATE;
}

/* Commit u (certified or not) to slot j at clock time `at`, refused after slot j's release
 * time; an accepted commit chains its backups. */
static int ds_commit(ds_capsule *c, struct ds_fast_mem *m, long long j, const double *xh,
                     const double *u, int certified, double at, double *rec) {
    int accepted, chain;
    rec[DS_REC_AT] = at;
    accepted = !(at > m->t0 + (double)j * m->period);
    rec[DS_REC_ACCEPTED] = accepted;
    m->next_commit = j + 1;
    if (accepted) {
        double b0;
        ds_set(m->slots, j, u, certified, DS_REL_COMMITTED, DS_RING_MASK);
        if (DS_FAST_BACKUPS > 0) {
            b0 = ds_fast_now();
            chain = ds_chain(c, m, j, xh, u);
            rec[DS_REC_CHAIN_LATENCY] = ds_fast_now() - b0;
            rec[DS_REC_CHAIN] = chain < 0 ? 0 : chain;
            if (chain < 0) return DS_BAD_NOMINAL;
            if (c->failed) return DS_EVAL_FAILED;
        }
    }
    return DS_OK;
}

int ds_fast_step(ds_capsule *c, long long k, const double *x, double now, double duration,
                 double extra, double *rec) {
    struct ds_fast_mem *m = ds_fast_loaded(c);
    double t_start = ds_fast_now();
    double *xh, *uh, *u;
    double filt[DS_FOUT], at, elapsed;
    const struct ds_fast_entry *p;
    long long j = k + DS_FAST_TAU, age = 0;
    int status, source, certified;
    if (m == NULL || !m->started || x == NULL || rec == NULL || k + 1 != m->next_release ||
        !m->have_last)
        return DS_BAD_ARGUMENT;
    if (ds_slot_at(m, j) != NULL) return DS_BAD_ARGUMENT; /* committed twice */
    c->failed = 0;
    xh = rec + DS_REC_X_PREDICTED;
    uh = rec + DS_REC_U_NOMINAL;
    u = rec + DS_REC_U;
    rec[DS_REC_INSTANT] = (double)k;
    rec[DS_REC_SLOT] = (double)j;
    rec[DS_REC_CHAIN] = 0.0;
    rec[DS_REC_CHAIN_LATENCY] = 0.0;
    rec[DS_REC_ACCEPTED] = 0.0;
    /* eq. 18 over the inputs of slots k .. k + tau_s - 1 */
    status = ds_fast_predict(c, m, k, x, xh);
    if (status != DS_OK) return status;
    /* the proposal for slot j, else the policy, else the proposal held */
#if DS_FAST_POLICY == DS_FAST_POLICY_NOMINAL
    if (!m->policy_off) {
        if (ds_policy(c, xh, uh)) {
            source = DS_SRC_INLINE;
            age = 0;
        } else {
            if (c->failed) return DS_EVAL_FAILED;
#if DS_FAST_POLICY_RAISE
            rec[DS_REC_SOURCE] = DS_SRC_INLINE;
            return DS_BAD_NOMINAL; /* nothing committed; rec holds the nominal's value */
#else
            ds_copy(uh, m->held_u, DS_NU);
            source = DS_SRC_HELD;
            age = -1;
#endif
        }
        ds_copy(m->held_u, uh, DS_NU);
        m->held_start = k;
    } else
#endif
    {
        p = ds_take(m, j);
        if (p != NULL) {
            ds_copy(uh, p->u, DS_NU);
            source = p->kind == 0 ? DS_SRC_FRESH : DS_SRC_PLAN;
            age = j - p->start;
        } else {
#if DS_FAST_POLICY == DS_FAST_POLICY_FALLBACK
            if (!ds_policy(c, xh, uh)) return c->failed ? DS_EVAL_FAILED : DS_BAD_NOMINAL;
            source = DS_SRC_BACKUP_POLICY;
            age = 0;
#else
            ds_copy(uh, m->held_u, DS_NU);
            source = DS_SRC_HELD;
            age = m->held_start >= 0 ? j - m->held_start : -1;
#endif
        }
    }
    rec[DS_REC_SOURCE] = source;
    rec[DS_REC_AGE] = (double)age;
    /* the shield (eqs. 20-21) at xhat, or for the existing method (Prop. 1) at the
     * augmented state [x(k), inputs of slots k .. k + tau - 1] */
#if DS_AUGMENTED
    {
        double s[DS_NS];
        ds_copy(s, x, DS_NX);
        ds_copy(s + DS_NX, m->plan, DS_NU * DS_TAU);
        status = ds_filter_unchecked(c, s, uh, filt);
    }
#else
    status = ds_filter_unchecked(c, xh, uh, filt);
#endif
    rec[DS_REC_STATUS] = status;
    if (status == DS_FALLBACK || status > DS_INFEASIBLE) return status; /* nothing committed */
    ds_copy(u, filt, DS_NU);
    rec[DS_REC_PSI] = filt[DS_NU + DS_M];
    certified = status <= DS_MODIFIED;
    rec[DS_REC_CERTIFIED] = certified;
    rec[DS_REC_MODIFIED] = status != DS_PASS;
    if (status == DS_INFEASIBLE && DS_FAST_RAISE) return DS_INFEASIBLE;
    /* the commit, refused after slot j's release time */
    rec[DS_REC_LATENCY] = ds_fast_now() - t_start;
    elapsed = duration < 0.0 ? rec[DS_REC_LATENCY] : duration;
    rec[DS_REC_DURATION] = elapsed + extra;
    at = now + (elapsed + extra);
    return ds_commit(c, m, j, xh, u, certified, at, rec);
}

int ds_fast_commit(ds_capsule *c, long long k, const double *u, int certified, double at,
                   double *rec) {
    struct ds_fast_mem *m = ds_fast_loaded(c);
    long long j = k + DS_FAST_TAU;
    if (m == NULL || !m->started || u == NULL || rec == NULL || k + 1 != m->next_release ||
        m->next_commit > j || ds_slot_at(m, j) != NULL)
        return DS_BAD_ARGUMENT;
    if (!ds_all_finite(u, DS_NU)) return DS_BAD_NOMINAL;
    c->failed = 0;
    if (rec + DS_REC_U != u) ds_copy(rec + DS_REC_U, u, DS_NU);
    rec[DS_REC_INSTANT] = (double)k;
    rec[DS_REC_SLOT] = (double)j;
    rec[DS_REC_CERTIFIED] = certified != 0;
    rec[DS_REC_CHAIN] = 0.0;
    rec[DS_REC_CHAIN_LATENCY] = 0.0;
    return ds_commit(c, m, j, rec + DS_REC_X_PREDICTED, rec + DS_REC_U, certified != 0, at,
                     rec);
}

int ds_fast_predict_state(ds_capsule *c, long long k, const double *x, double *xh) {
    struct ds_fast_mem *m = ds_fast_loaded(c);
    if (m == NULL || x == NULL || xh == NULL) return DS_BAD_ARGUMENT;
    c->failed = 0;
    return ds_fast_predict(c, m, k, x, xh);
}

int ds_fast_update(ds_capsule *c, long long k, const double *x, const double *proposal,
                   long long proposal_slot, double now, double *command, double *rec,
                   ds_fast_apply_fn apply, void *ctx) {
    double rel[DS_REL_SIZE], own[DS_REC_SIZE];
    int status = ds_fast_release(c, k, rel);
    if (status != DS_OK) return status;
    if (apply != NULL) apply(ctx, k, rel + DS_REL_U, rel[DS_REL_CERTIFIED] != 0.0);
    if (command != NULL) ds_copy(command, rel + DS_REL_U, DS_NU);
    if (proposal != NULL) {
        status = ds_fast_offer(c, proposal_slot, k, 1, proposal);
        if (status != DS_OK) return status;
    }
    return ds_fast_step(c, k, x, now, -1.0, 0.0, rec != NULL ? rec : own);
}

int ds_fast_inflight(ds_capsule *c, double *u) {
    struct ds_fast_mem *m = ds_fast_loaded(c);
    int i;
    if (m == NULL || u == NULL) return DS_BAD_ARGUMENT;
    for (i = 0; i < DS_FAST_TAU; ++i) {
        const double *p = ds_planned_of(m, m->next_release + i);
        if (p == NULL) return DS_BAD_ARGUMENT;
        ds_copy(u + i * DS_NU, p, DS_NU);
    }
    return DS_OK;
}

int ds_fast_use_policy(ds_capsule *c, int on) {
    struct ds_fast_mem *m = ds_fast_of(c);
    if (m == NULL) return DS_BAD_ARGUMENT;
    m->policy_off = !on;
    return DS_OK;
}

/* ------------------------------------------------------------------ the bound calls */

int ds_fast_bind(ds_capsule *c, double *io, double *rec, double *rel, double *offer) {
    struct ds_fast_mem *m = ds_fast_of(c);
    if (m == NULL) return DS_BAD_ARGUMENT;
    m->io = io;
    m->rec = rec;
    m->rel = rel;
    m->offer = offer;
    return DS_OK;
}

/* The offers staged in the inbox (io[DS_IO_OFFERS] entries of slot, start, rows and rows x
 * NU inputs, in io[DS_IO_INBOX] doubles), in order; the count is reset, or set to -1 when
 * an offer failed (its status returned, the later ones dropped). */
static int ds_take_inbox(ds_capsule *c, struct ds_fast_mem *m) {
    double *io = m->io;
    const double *e = m->offer;
    long long used = 0, cap = (long long)io[DS_IO_INBOX];
    int n = (int)io[DS_IO_OFFERS], i;
    if (n <= 0) return DS_OK;
    io[DS_IO_OFFERS] = 0.0;
    if (e == NULL) return DS_BAD_ARGUMENT;
    for (i = 0; i < n; ++i) {
        int rows, status;
        if (used + 3 > cap) {
            io[DS_IO_OFFERS] = -1.0;
            return DS_BAD_ARGUMENT;
        }
        rows = (int)e[2];
        if (rows < 1 || used + 3 + (long long)rows * DS_NU > cap) {
            io[DS_IO_OFFERS] = -1.0;
            return DS_BAD_ARGUMENT;
        }
        status = ds_fast_offer(c, (long long)e[0], (long long)e[1], rows, e + 3);
        if (status != DS_OK) {
            io[DS_IO_OFFERS] = -1.0;
            return status;
        }
        used += 3 + (long long)rows * DS_NU;
        e += 3 + rows * DS_NU;
    }
    return DS_OK;
}

static struct ds_fast_mem *ds_fast_bound(ds_capsule *c) {
    struct ds_fast_mem *m = ds_fast_of(c);
    if (m == NULL || m->io == NULL || m->rec == NULL || m->rel == NULL) return NULL;
    return m;
}

int ds_fast_release_io(ds_capsule *c) {
    struct ds_fast_mem *m = ds_fast_bound(c);
    if (m == NULL) return DS_BAD_ARGUMENT;
    return ds_fast_release(c, (long long)m->io[DS_IO_K], m->rel);
}

int ds_fast_offer_io(ds_capsule *c) {
    struct ds_fast_mem *m = ds_fast_bound(c);
    if (m == NULL || ds_fast_loaded(c) == NULL) return DS_BAD_ARGUMENT;
    return ds_take_inbox(c, m);
}

int ds_fast_step_io(ds_capsule *c) {
    struct ds_fast_mem *m = ds_fast_bound(c);
    const double *io;
    int status;
    if (m == NULL || ds_fast_loaded(c) == NULL) return DS_BAD_ARGUMENT;
    status = ds_take_inbox(c, m);
    if (status != DS_OK) return status;
    io = m->io;
    return ds_fast_step(c, (long long)io[DS_IO_K], io + DS_IO_X, io[DS_IO_NOW],
                        io[DS_IO_DURATION], io[DS_IO_EXTRA], m->rec);
}

/* What one release and a failed step change, to undo them: the released slot's entry and
 * backup (release only marks them free), the last input, the held proposal. */
struct ds_fast_undo {
    long long k, held_start;
    int slot, backup, have_last;
    double last_u[DS_NU], held_u[DS_NU];
};

static void ds_fast_save(const struct ds_fast_mem *m, struct ds_fast_undo *u) {
    long long k = m->next_release;
    u->k = k;
    u->slot = m->slots[k & DS_RING_MASK].slot == k;
    u->backup = m->backups[k & DS_RING_MASK].slot == k;
    u->have_last = m->have_last;
    ds_copy(u->last_u, m->last_u, DS_NU);
    ds_copy(u->held_u, m->held_u, DS_NU);
    u->held_start = m->held_start;
}

static void ds_fast_undo(struct ds_fast_mem *m, const struct ds_fast_undo *u) {
    long long k = u->k, j = k + DS_FAST_TAU;
    struct ds_fast_entry *p = &m->proposals[j % DS_FAST_PLAN];
    if (u->slot) m->slots[k & DS_RING_MASK].slot = k;
    if (u->backup) m->backups[k & DS_RING_MASK].slot = k;
    m->next_release = k;
    m->have_last = u->have_last;
    ds_copy(m->last_u, u->last_u, DS_NU);
    ds_copy(m->held_u, u->held_u, DS_NU);
    m->held_start = u->held_start;
    if (p->slot == j && p->start == k) p->slot = -1; /* this instant's own proposal */
}

/* The paper's controller on a virtual clock with zero compute time: instant k is the next
 * slot to release, its clock time t0 + k T; an instant that fails changes nothing (the
 * release is undone, the instant's proposal dropped), so the caller can step it again. */
int ds_fast_advance_io(ds_capsule *c) {
    struct ds_fast_mem *m = ds_fast_bound(c);
    struct ds_fast_undo undo;
    long long k;
    int status;
    if (m == NULL || ds_fast_loaded(c) == NULL || !m->started) return DS_BAD_ARGUMENT;
    ds_fast_save(m, &undo);
    k = m->next_release;
    status = ds_fast_release(c, k, m->rel);
    if (status == DS_OK) status = ds_take_inbox(c, m);
    if (status == DS_OK)
        status = ds_fast_step(c, k, m->io + DS_IO_X, m->t0 + (double)k * m->period, 0.0, 0.0,
                              m->rec);
    if (status != DS_OK && m->next_commit <= k + DS_FAST_TAU) ds_fast_undo(m, &undo);
    return status;
}

int ds_fast_begin_io(ds_capsule *c) {
    struct ds_fast_mem *m = ds_fast_bound(c);
    long long k;
    if (m == NULL || ds_fast_loaded(c) == NULL || !m->started) return DS_BAD_ARGUMENT;
    k = m->next_release;
    c->failed = 0;
    m->rec[DS_REC_INSTANT] = (double)k;
    m->rec[DS_REC_SLOT] = (double)(k + DS_FAST_TAU);
    return ds_fast_predict(c, m, k, m->io + DS_IO_X, m->rec + DS_REC_X_PREDICTED);
}

int ds_fast_commit_io(ds_capsule *c) {
    struct ds_fast_mem *m = ds_fast_bound(c);
    struct ds_fast_undo undo;
    long long k;
    int status;
    if (m == NULL || ds_fast_loaded(c) == NULL || !m->started) return DS_BAD_ARGUMENT;
    ds_fast_save(m, &undo);
    k = m->next_release;
    status = ds_fast_release(c, k, m->rel);
    if (status == DS_OK)
        status = ds_fast_commit(c, k, m->io + DS_IO_U, m->io[DS_IO_CERTIFIED] != 0.0,
                                m->t0 + (double)k * m->period, m->rec);
    if (status != DS_OK && m->next_commit <= k + DS_FAST_TAU) ds_fast_undo(m, &undo);
    return status;
}
