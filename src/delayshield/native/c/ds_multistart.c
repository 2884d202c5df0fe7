/*
 * delayshield native runtime, solver part: eq. 21 for several inputs by CasADi's sqpmethod
 * (generated: `shield_projection`), driven here from deterministic starts, the twin of
 * MultiStartSolver.solve / NLPSolver.local in delayshield/solvers/nlp.py: starts u_H
 * clipped to the box, up to DS_MS_CORNERS box corners, the box centre (duplicates
 * skipped); each local solution clipped to the box counts when every psi_r^i >= margin -
 * DS_MS_ACCEPT_TOL; the nearest is kept (the first of equally near ones). No local
 * solution, or an uncertified one: the lexicographic best effort (ds_lexicographic.c)
 * starts from it. Its memory is c->parts.multistart (ds_multistart.h).
 */
#include "ds_shield.h"

#if DS_SOLVER == DS_SOLVER_MULTISTART

void ds_nlpsol_call(ds_capsule *c, ds_eval_fn fn, int index, const double *const *in,
                    double *const *out);

static void ds_ms_clip(const double *u, double *out) {
    int j;
    for (j = 0; j < DS_NU; ++j) out[j] = u[j] < ds_lb[j] ? ds_lb[j] : (u[j] > ds_ub[j] ? ds_ub[j] : u[j]);
}

/* The starts: clip(u_H), the corners (the last input fastest), the centre; deduplicated. */
static int ds_ms_starts(struct ds_multistart_mem *m, const double *uh) {
    double lo[DS_NU], hi[DS_NU], pt[DS_NU];
    int j, k, n = 0, finite = 1;
    for (j = 0; j < DS_NU; ++j) {
        if (!(isfinite(ds_lb[j]) && isfinite(ds_ub[j]))) finite = 0;
    }
    for (j = 0; j < DS_NU; ++j) {
        lo[j] = finite ? ds_lb[j] : (isfinite(ds_lb[j]) ? ds_lb[j] : uh[j] - DS_SEARCH_RADIUS);
        hi[j] = finite ? ds_ub[j] : (isfinite(ds_ub[j]) ? ds_ub[j] : uh[j] + DS_SEARCH_RADIUS);
    }
    for (k = -1; k <= DS_MS_CORNERS; ++k) {
        int i, dup = 0;
        if (k < 0) {
            ds_ms_clip(uh, pt);
        } else if (k < DS_MS_CORNERS) {
            if (!finite || k >= (1 << (DS_NU < 30 ? DS_NU : 30))) continue;
            for (j = 0; j < DS_NU; ++j) pt[j] = ((k >> (DS_NU - 1 - j)) & 1) ? ds_ub[j] : ds_lb[j];
        } else {
            for (j = 0; j < DS_NU; ++j) pt[j] = 0.5 * (lo[j] + hi[j]);
        }
        for (i = 0; i < n; ++i) {
            if (memcmp(m->starts[i], pt, sizeof pt) == 0) dup = 1;
        }
        if (!dup) memcpy(m->starts[n++], pt, sizeof pt);
    }
    return n;
}

int ds_solve(ds_capsule *c, const double *x, const double *uh, double *u) {
    struct ds_multistart_mem *m = &c->parts.multistart;
    int i, j, k, n, have = 0, have_most = 0;
    double best_dist = INFINITY, most_psi = 0.0;
    memcpy(m->p, x, sizeof(double) * DS_NS);
    memcpy(m->p + DS_NS, uh, sizeof(double) * DS_NU);
    for (i = 0; i < DS_M; ++i) {
        m->lbg[i] = DS_MARGIN;
        m->ubg[i] = INFINITY;
        m->lam_g0[i] = 0.0;
    }
    for (j = 0; j < DS_NU; ++j) m->lam_x0[j] = 0.0;
    n = ds_ms_starts(m, uh);
    for (k = 0; k < n; ++k) {
        double psi;
        int found = 1, clipped = 0;
        const double *in[8];
        double *out[6];
        ds_ms_clip(m->starts[k], m->x0);
        in[0] = m->x0; in[1] = m->p; in[2] = ds_lb; in[3] = ds_ub;
        in[4] = m->lbg; in[5] = m->ubg; in[6] = m->lam_x0; in[7] = m->lam_g0;
        out[0] = m->out_x; out[1] = &m->out_f; out[2] = m->out_g;
        out[3] = m->out_lam_x; out[4] = m->out_lam_g; out[5] = m->out_lam_p;
        ds_nlpsol_call(c, shield_projection, DS_FN_shield_projection, in, out);
        if (c->failed) return DS_EVAL_FAILED;
        if (!ds_all_finite(m->out_x, DS_NU)) {
            /* Projection(u=start, psi=-inf, found=False) */
            if (!have_most || -INFINITY > most_psi) {
                memcpy(m->most, m->x0, sizeof(double) * DS_NU);
                most_psi = -INFINITY;
                have_most = 1;
            }
            continue;
        }
        ds_ms_clip(m->out_x, m->cand);
        for (j = 0; j < DS_NU; ++j) {
            if (m->cand[j] != m->out_x[j]) clipped = 1;
        }
        if (clipped) {
            ds_psi_all(c, x, m->cand, m->g);
            if (c->failed) return DS_EVAL_FAILED;
        } else {
            memcpy(m->g, m->out_g, sizeof(double) * DS_M);
        }
        for (i = 0; i < DS_M; ++i) {
            if (!(m->g[i] >= DS_MARGIN - DS_MS_ACCEPT_TOL)) found = 0;
        }
        psi = ds_min(m->g, DS_M);
        if (found) {
            double dist = 0.0;
            for (j = 0; j < DS_NU; ++j) {
                double d = m->cand[j] - uh[j];
                dist += d * d;
            }
            if (!have || dist < best_dist) {
                memcpy(m->best, m->cand, sizeof(double) * DS_NU);
                best_dist = dist;
                have = 1;
            }
        }
        if (!have_most || psi > most_psi) {
            memcpy(m->most, m->cand, sizeof(double) * DS_NU);
            most_psi = psi;
            have_most = 1;
        }
    }
    memcpy(u, have ? m->best : m->most, sizeof(double) * DS_NU);
    return ds_finish_solve(c, x, u, have);
}

#endif
