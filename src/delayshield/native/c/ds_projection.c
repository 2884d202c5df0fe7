/*
 * delayshield native runtime, solver part: eq. 21 for several inputs and any barriers by
 * sequential exact projections (the twin of SequentialProjectionSolver in
 * delayshield/solvers/exact.py, operation for operation): from a start, u_H is projected
 * exactly (ds_ldp.c, DAQP, polished) onto the barriers linearised at the current point
 * (the generated shield_linearization) and the box, until no input moves by more than
 * 1e-12 (1 + max |u|) or DS_PJ_MAX_ITER iterations; an answer counts when every
 * psi_r^i >= margin - DS_MS_ACCEPT_TOL. Starts: u_H clipped; only if it finds nothing, up
 * to DS_MS_CORNERS box corners and the box centre, the nearest answer kept. No answer, or
 * an uncertified one: the lexicographic best effort. Its memory is c->parts.projection.
 */
#include "ds_shield.h"

#if DS_SOLVER == DS_SOLVER_PROJECTION

int ds_ldp_project(struct ds_ldp_mem *m, const double *uh, double *u);

static void ds_pj_clip(const double *u, double *out) {
    int j;
    for (j = 0; j < DS_NU; ++j) out[j] = u[j] < ds_lb[j] ? ds_lb[j] : (u[j] > ds_ub[j] ? ds_ub[j] : u[j]);
}

/* The iterations from start: the answer in p->u, its min psi in *psi; 1 if found. */
static int ds_pj_local(ds_capsule *c, const double *x, const double *uh, const double *start,
                       double *psi_min) {
    struct ds_projection_mem *p = &c->parts.projection;
    struct ds_ldp_mem *l = &c->parts.ldp;
    int it, i, j;
    ds_pj_clip(start, p->u);
    for (it = 0; it < DS_PJ_MAX_ITER; ++it) {
        double step = 0.0, size = 0.0;
        c->arg[0] = x;
        c->arg[1] = p->u;
        c->res[0] = p->psi;
        c->res[1] = p->jac;
        if (shield_linearization(c->arg, c->res, c->iw, c->w,
                                 c->mem[DS_FN_shield_linearization]))
            c->failed = 1;
        if (c->failed) return 0;
        for (i = 0; i < DS_M; ++i) {
            double acc = p->psi[i] - DS_MARGIN;
            for (j = 0; j < DS_NU; ++j) {
                l->g[i * DS_NU + j] = p->jac[i + j * DS_M];
                acc -= p->jac[i + j * DS_M] * p->u[j];
            }
            l->e[i] = acc;
        }
        if (!ds_ldp_project(l, uh, p->next)) {
            *psi_min = -INFINITY;
            return 0;
        }
        for (j = 0; j < DS_NU; ++j) {
            double d = fabs(p->next[j] - p->u[j]), s = fabs(p->u[j]);
            if (d > step) step = d;
            if (s > size) size = s;
        }
        memcpy(p->u, p->next, sizeof(double) * DS_NU);
        if (step <= 1e-12 * (1.0 + size)) break;
    }
    ds_psi_all(c, x, p->u, p->g);
    if (c->failed) return 0;
    *psi_min = ds_min(p->g, DS_M);
    for (i = 0; i < DS_M; ++i) {
        if (!(p->g[i] >= DS_MARGIN - DS_MS_ACCEPT_TOL)) return 0;
    }
    return 1;
}

/* The further starts: the corners (the last input fastest), the centre; without the ones
 * equal to clip(u_H) or to an earlier start. */
static int ds_pj_starts(struct ds_projection_mem *p, const double *uh) {
    double lo[DS_NU], hi[DS_NU], pt[DS_NU], first[DS_NU];
    int j, k, n = 0, finite = 1;
    for (j = 0; j < DS_NU; ++j) {
        if (!(isfinite(ds_lb[j]) && isfinite(ds_ub[j]))) finite = 0;
        lo[j] = isfinite(ds_lb[j]) ? ds_lb[j] : uh[j] - DS_SEARCH_RADIUS;
        hi[j] = isfinite(ds_ub[j]) ? ds_ub[j] : uh[j] + DS_SEARCH_RADIUS;
    }
    ds_pj_clip(uh, first);
    for (k = 0; k <= DS_MS_CORNERS; ++k) {
        int i, dup;
        if (k < DS_MS_CORNERS) {
            if (!finite || k >= (1 << (DS_NU < 30 ? DS_NU : 30))) continue;
            for (j = 0; j < DS_NU; ++j) pt[j] = ((k >> (DS_NU - 1 - j)) & 1) ? ds_ub[j] : ds_lb[j];
        } else {
            for (j = 0; j < DS_NU; ++j) pt[j] = 0.5 * (lo[j] + hi[j]);
        }
        dup = memcmp(first, pt, sizeof pt) == 0;
        for (i = 0; i < n; ++i) {
            if (memcmp(p->starts[i], pt, sizeof pt) == 0) dup = 1;
        }
        if (!dup) memcpy(p->starts[n++], pt, sizeof pt);
    }
    return n;
}

int ds_solve(ds_capsule *c, const double *x, const double *uh, double *u) {
    struct ds_projection_mem *p = &c->parts.projection;
    double psi, most_psi, best_dist = INFINITY;
    int found, have = 0, n, k, j;
    found = ds_pj_local(c, x, uh, uh, &psi);
    if (c->failed) return DS_EVAL_FAILED;
    if (found) {
        memcpy(u, p->u, sizeof(double) * DS_NU);
    } else {
        memcpy(p->most, p->u, sizeof(double) * DS_NU);
        most_psi = psi;
        n = ds_pj_starts(p, uh);
        for (k = 0; k < n; ++k) {
            found = ds_pj_local(c, x, uh, p->starts[k], &psi);
            if (c->failed) return DS_EVAL_FAILED;
            if (found) {
                double dist = 0.0;
                for (j = 0; j < DS_NU; ++j) {
                    double d = p->u[j] - uh[j];
                    dist += d * d;
                }
                if (!have || dist < best_dist) {
                    memcpy(p->best, p->u, sizeof(double) * DS_NU);
                    best_dist = dist;
                    have = 1;
                }
            }
            if (psi > most_psi) {
                memcpy(p->most, p->u, sizeof(double) * DS_NU);
                most_psi = psi;
            }
        }
        memcpy(u, have ? p->best : p->most, sizeof(double) * DS_NU);
        found = have;
    }
    return ds_finish_solve(c, x, u, found);
}

#endif
