/*
 * delayshield native runtime: the best effort for several inputs when no input is
 * permissive, lexicographic over the barrier priorities (the twin of
 * LexicographicBestEffort._solve_nlp and Shield._best_effort in Python, operation for
 * operation): group by group, the most important first, the epigraph problem
 * max s s.t. psi_i - s >= 0 (i in the group), psi_j >= level_j (higher groups) is solved by
 * the generated sqpmethod `shield_lexicographic` from a few starts; a group that reaches the
 * margin is kept at it, the first one that cannot ends the search. The answer is compared
 * with the solver's own start by the saturated lexicographic score and the better one is
 * returned (ds_filter certifies it; it is only certified if it is permissive after all).
 * Its memory is c->parts.lexicographic (ds_lexicographic.h).
 */
#include "ds_shield.h"

#if DS_HAS_BEST_EFFORT

int ds_best_effort(ds_capsule *c, const double *x, const double *start, double *u);

static const int ds_group_of[DS_M] = DS_GROUP_OF_VALUES;

/* Run a generated nlpsol (8 inputs, 6 outputs, CasADi's order) on the capsule's memory. */
void ds_nlpsol_call(ds_capsule *c, ds_eval_fn fn, int index, const double *const *in,
                    double *const *out) {
    int i;
    for (i = 0; i < 8; ++i) c->arg[i] = in[i];
    for (i = 0; i < 6; ++i) c->res[i] = out[i];
    if (fn(c->arg, c->res, c->iw, c->w, c->mem[index])) c->failed = 1;
}

/* The end of every several-input solver: a found answer u that certifies is the answer
 * (DS_MODIFIED); otherwise the best effort starts from u (as Shield._project in Python). */
int ds_finish_solve(ds_capsule *c, const double *x, double *u, int found) {
    if (found) {
        double psi[DS_M];
        ds_psi_all(c, x, u, psi);
        if (c->failed) return DS_EVAL_FAILED;
        if (ds_certified(ds_min(psi, DS_M), u, 1)) return DS_MODIFIED;
    }
    return ds_best_effort(c, x, u, u);
}

static double ds_slack(double s) { return 1e-9 * (1.0 + fabs(s)); }

/* psi_r^i(x, u) of every barrier, NaN -> -inf. */
static void ds_values(ds_capsule *c, const double *x, const double *u, double *v) {
    int i;
    ds_psi_all(c, x, u, v);
    for (i = 0; i < DS_M; ++i) {
        if (isnan(v[i])) v[i] = -INFINITY;
    }
}

/* The higher groups' levels hold at v (group `grp` is free). */
static int ds_keeps(const double *v, const double *lbg, int grp) {
    double big = 0.0;
    int i;
    for (i = 0; i < DS_M; ++i) {
        if (isfinite(lbg[i]) && ds_group_of[i] != grp && fabs(lbg[i]) > big) big = fabs(lbg[i]);
    }
    for (i = 0; i < DS_M; ++i) {
        if (isfinite(lbg[i]) && ds_group_of[i] != grp && !(v[i] >= lbg[i] - ds_slack(big)))
            return 0;
    }
    return 1;
}

static double ds_group_min(const double *v, int grp) {
    double s = INFINITY;
    int i;
    for (i = 0; i < DS_M; ++i) {
        if (ds_group_of[i] == grp && !(v[i] >= s)) s = v[i];
    }
    return s;
}

static void ds_clip(const double *u, double *out) {
    int j;
    for (j = 0; j < DS_NU; ++j) out[j] = u[j] < ds_lb[j] ? ds_lb[j] : (u[j] > ds_ub[j] ? ds_ub[j] : u[j]);
}

/* The starts of one stage after the stage's best: clip(start), the centre, the corners. */
static int ds_lex_starts(struct ds_lexicographic_mem *m) {
    double lo[DS_NU], hi[DS_NU];
    int j, k, n = 0;
    for (j = 0; j < DS_NU; ++j) {
        lo[j] = isfinite(ds_lb[j]) ? ds_lb[j] : m->start[j] - DS_SEARCH_RADIUS;
        hi[j] = isfinite(ds_ub[j]) ? ds_ub[j] : m->start[j] + DS_SEARCH_RADIUS;
    }
    ds_clip(m->start, m->starts[n++]);
    for (j = 0; j < DS_NU; ++j) m->starts[n][j] = 0.5 * (lo[j] + hi[j]);
    ++n;
    /* itertools.product(*zip(lo, hi)): the last input varies fastest */
    for (k = 0; k < 4 && k < (1 << (DS_NU < 30 ? DS_NU : 30)); ++k) {
        for (j = 0; j < DS_NU; ++j) {
            int bit = (k >> (DS_NU - 1 - j)) & 1;
            m->starts[n][j] = bit ? hi[j] : lo[j];
        }
        ++n;
    }
    return n;
}

static void ds_lex_nlp(ds_capsule *c, struct ds_lexicographic_mem *m) {
    const double *in[8];
    double *out[6];
    in[0] = m->x0; in[1] = m->p; in[2] = m->lbx; in[3] = m->ubx;
    in[4] = m->lbg; in[5] = m->ubg; in[6] = m->lam_x0; in[7] = m->lam_g0;
    out[0] = m->out_x; out[1] = &m->out_f; out[2] = m->out_g;
    out[3] = m->out_lam_x; out[4] = m->out_lam_g; out[5] = m->out_lam_p;
    ds_nlpsol_call(c, shield_lexicographic, DS_FN_shield_lexicographic, in, out);
}

static void ds_lex_key(ds_capsule *c, const double *x, const double *u, double *key) {
    struct ds_lexicographic_mem *m = &c->parts.lexicographic;
    int g;
    ds_psi_all(c, x, u, m->v);
    for (g = 0; g < DS_N_GROUPS; ++g) {
        double s = INFINITY;
        int i;
        for (i = 0; i < DS_M; ++i) {
            if (ds_group_of[i] != g) continue;
            if (isnan(m->v[i])) s = -INFINITY;
            else if (m->v[i] < s) s = m->v[i];
        }
        key[g] = s < DS_MARGIN ? s : DS_MARGIN;
    }
}

/* The best-effort input for start (written to u; u may alias start): always DS_MODIFIED,
 * ds_filter certifies. */
int ds_best_effort(ds_capsule *c, const double *x, const double *start, double *u) {
    struct ds_lexicographic_mem *m = &c->parts.lexicographic;
    int i, j, g, k, n_starts, have;
    double stage_s;
    memcpy(m->start, start, sizeof(double) * DS_NU);
    for (j = 0; j < DS_NU; ++j) {
        if (!isfinite(m->start[j])) {
            for (k = 0; k < DS_NU; ++k) m->start[k] = 0.0;
            break;
        }
    }
    for (i = 0; i < DS_M; ++i) {
        m->lbg[i] = -INFINITY;
        m->ubg[i] = INFINITY;
        m->lam_g0[i] = 0.0;
    }
    memcpy(m->p, x, sizeof(double) * DS_NS);
    for (j = 0; j < DS_NU; ++j) {
        m->lbx[j] = ds_lb[j];
        m->ubx[j] = ds_ub[j];
    }
    m->lbx[DS_NU] = -1e6;
    m->ubx[DS_NU] = 1e6;
    for (j = 0; j <= DS_NU; ++j) m->lam_x0[j] = 0.0;
    ds_clip(m->start, m->best);
    n_starts = ds_lex_starts(m);
    for (g = 0; g < DS_N_GROUPS; ++g) {
        for (i = 0; i < DS_M; ++i) {
            m->p[DS_NS + i] = ds_group_of[i] == g ? 1.0 : 0.0;
            if (ds_group_of[i] == g) m->lbg[i] = 0.0;
        }
        have = 0;
        stage_s = -INFINITY;
        for (k = -1; k < n_starts; ++k) {
            const double *u0 = k < 0 ? m->best : m->starts[k];
            double s0;
            ds_values(c, x, u0, m->v);
            s0 = ds_keeps(m->v, m->lbg, g) ? ds_group_min(m->v, g) : -INFINITY;
            if (s0 > stage_s) {
                memcpy(m->stage, u0, sizeof(double) * DS_NU);
                stage_s = s0;
                have = 1;
            }
            memcpy(m->x0, u0, sizeof(double) * DS_NU);
            m->x0[DS_NU] = isfinite(s0) ? s0 : 0.0;
            ds_lex_nlp(c, m);
            if (c->failed) return DS_EVAL_FAILED;
            ds_clip(m->out_x, m->cand);
            if (!ds_all_finite(m->cand, DS_NU)) continue;
            ds_values(c, x, m->cand, m->v);
            if (ds_keeps(m->v, m->lbg, g)) {
                double s = ds_group_min(m->v, g);
                if (s > stage_s) {
                    memcpy(m->stage, m->cand, sizeof(double) * DS_NU);
                    stage_s = s;
                    have = 1;
                }
            }
        }
        if (!have) break;
        memcpy(m->best, m->stage, sizeof(double) * DS_NU);
        if (stage_s < DS_MARGIN) break;
        for (i = 0; i < DS_M; ++i) {
            if (ds_group_of[i] == g) m->lbg[i] = DS_MARGIN;
        }
    }
    /* the better of the solver's start and the lexicographic answer (ties: the start) */
    ds_lex_key(c, x, m->start, m->key_a);
    ds_lex_key(c, x, m->best, m->key_b);
    if (c->failed) return DS_EVAL_FAILED;
    for (g = 0; g < DS_N_GROUPS; ++g) {
        if (m->key_b[g] > m->key_a[g]) {
            memcpy(u, m->best, sizeof(double) * DS_NU);
            return DS_MODIFIED;
        }
        if (m->key_b[g] < m->key_a[g]) break;
    }
    memcpy(u, m->start, sizeof(double) * DS_NU);
    return DS_MODIFIED;
}

#endif
