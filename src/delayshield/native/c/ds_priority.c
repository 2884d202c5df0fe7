/*
 * delayshield native runtime: the best effort for one input when no input is permissive
 * and the barriers have priorities, lexicographic (the twin of
 * LexicographicBestEffort._solve_scalar and Shield._best_effort, operation for operation).
 *
 * On a uniform grid of DS_LEX1_GRID points (np.linspace over the bounds, or the start
 * +- DS_LEX1_RADIUS on an unbounded side), group by group, the most important first: the
 * grid point with the largest smallest psi_r of the group among the points that keep every
 * higher group >= margin; a group that reaches the margin is kept at it, the first one that
 * cannot is refined by golden-section search around its best point (the higher groups kept)
 * and ends the search. The answer is compared with the solver's own best input by the
 * saturated lexicographic score and the better one is returned (ties: the solver's); the
 * caller certifies it. Its memory is c->parts.priority (ds_priority.h).
 */
#include "ds_shield.h"

#if DS_LEX1

static const int ds_lex1_group_of[DS_M] = DS_LEX1_GROUP_OF_VALUES;

/* psi_r^i at u into m->v (NaN -> -inf) and each group's smallest into m->score. */
static void ds_lex1_values(ds_capsule *c, const double *x, double u) {
    struct ds_priority_mem *m = &c->parts.priority;
    double uu = u;
    int i, g;
    ds_psi_all(c, x, &uu, m->v);
    for (g = 0; g < DS_LEX1_GROUPS; ++g) m->score[g] = INFINITY;
    for (i = 0; i < DS_M; ++i) {
        if (isnan(m->v[i])) m->v[i] = -INFINITY;
        g = ds_lex1_group_of[i];
        if (m->v[i] < m->score[g]) m->score[g] = m->v[i];
    }
}

/* The objective of the refinement of group grp: its smallest psi_r, -inf where a higher
 * group falls below the margin (less its slack). */
static double ds_lex1_phi(ds_capsule *c, const double *x, double u, int grp) {
    const struct ds_priority_mem *m = &c->parts.priority;
    const double floor_ = DS_MARGIN - 1e-9 * (1.0 + fabs(DS_MARGIN));
    int i;
    ds_lex1_values(c, x, u);
    for (i = 0; i < DS_M; ++i) {
        if (ds_lex1_group_of[i] < grp && m->v[i] < floor_) return -INFINITY;
    }
    return m->score[grp];
}

/* Point i of np.linspace(lo, hi, n): i * step + lo, the last one hi (numpy's special case of
 * a zero step: (i / div) * delta + lo). */
static double ds_lex1_grid(double lo, double hi, int n, int i) {
    double delta = hi - lo, div = (double)(n - 1), step = delta / div;
    if (i == n - 1) return hi;
    if (step == 0.0) return ((double)i / div) * delta + lo;
    return (double)i * step + lo;
}

/* LexicographicBestEffort._solve_scalar from start (finite). */
static double ds_lex1_solve(ds_capsule *c, const double *x, double start) {
    struct ds_priority_mem *m = &c->parts.priority;
    const int n = DS_LEX1_GRID;
    double lo = isfinite(ds_lb[0]) ? ds_lb[0] : start - DS_LEX1_RADIUS;
    double hi = isfinite(ds_ub[0]) ? ds_ub[0] : start + DS_LEX1_RADIUS;
    int i, g, last = 0;
    /* one pass: per group, the first grid point with the largest score among the points
       where every higher group is >= margin (np.argmax of the masked scores) */
    for (i = 0; i < n; ++i) {
        int keeps = 1;
        ds_lex1_values(c, x, ds_lex1_grid(lo, hi, n, i));
        for (g = 0; g < DS_LEX1_GROUPS; ++g) {
            double cand = keeps ? m->score[g] : -INFINITY;
            if (i == 0 || cand > m->best_v[g]) {
                m->best_v[g] = cand;
                m->best_i[g] = i;
            }
            if (!(m->score[g] >= DS_MARGIN)) keeps = 0;
        }
    }
    for (g = 0; g < DS_LEX1_GROUPS; ++g) {
        int b = m->best_i[g];
        double a_, b_, peak, g_peak;
        last = b;
        if (m->best_v[g] >= DS_MARGIN) continue;
        /* this group cannot be satisfied: refine its best grid cell, higher groups kept */
        a_ = ds_lex1_grid(lo, hi, n, b > 0 ? b - 1 : 0);
        b_ = ds_lex1_grid(lo, hi, n, b + 1 < n ? b + 1 : n - 1);
        peak = ds_golden(c, x, a_, b_, ds_lex1_phi, g, &g_peak);
        return g_peak > m->best_v[g] ? peak : ds_lex1_grid(lo, hi, n, b);
    }
    return ds_lex1_grid(lo, hi, n, last);
}

/* The saturated lexicographic score of u (lexicographic_key). */
static void ds_lex1_key(ds_capsule *c, const double *x, double u, double *key) {
    struct ds_priority_mem *m = &c->parts.priority;
    int g;
    ds_lex1_values(c, x, u);
    for (g = 0; g < DS_LEX1_GROUPS; ++g) key[g] = m->score[g] < DS_MARGIN ? m->score[g] : DS_MARGIN;
}

int ds_priority_finish(ds_capsule *c, const double *x, const double *uh, double *u,
                       int status) {
    struct ds_priority_mem *m = &c->parts.priority;
    double start, lex;
    int g;
    if (c->failed) return DS_EVAL_FAILED;
    if (status == DS_MODIFIED) {
        double psi[DS_M];
        ds_psi_all(c, x, u, psi);
        if (c->failed) return DS_EVAL_FAILED;
        if (ds_certified(ds_min(psi, DS_M), u, 1)) return DS_MODIFIED;
    } else if (status != DS_INFEASIBLE) {
        return status;
    }
    start = isfinite(u[0]) ? u[0] : uh[0];
    lex = ds_lex1_solve(c, x, start);
    ds_lex1_key(c, x, start, m->key_a);
    ds_lex1_key(c, x, lex, m->key_b);
    if (c->failed) return DS_EVAL_FAILED;
    u[0] = start;
    for (g = 0; g < DS_LEX1_GROUPS; ++g) {
        if (m->key_b[g] > m->key_a[g]) {
            u[0] = lex;
            break;
        }
        if (m->key_b[g] < m->key_a[g]) break;
    }
    return DS_MODIFIED; /* ds_filter certifies: DS_MODIFIED only if it is permissive */
}

#endif
