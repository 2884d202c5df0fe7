/*
 * delayshield native runtime: the exact Euclidean projection of u_H onto
 * {u | e_i + g_i^T u >= 0 (all i), lb <= u <= ub} (the twin of project_affine in
 * delayshield/solvers/exact.py), shared by the exact QP (ds_qp.c) and the sequential
 * projection (ds_projection.c).
 *
 * With v = u - u_H the projection is the least-distance problem min 1/2 |v|^2 subject to
 * lb - u_H <= v <= ub - u_H (DAQP's simple bounds) and g_i^T v >= -(e_i + g_i^T u_H), which
 * the vendored DAQP (dual active-set, exact after finitely many working-set changes) solves
 * on a statically allocated workspace (no malloc, no setup). Its optimal working set is
 * then polished exactly as in Python: the point is recomputed from the active rows and the
 * active bounds by one fixed sequence of operations (Cholesky of the Gram matrix), so both
 * paths give the same bits whenever they find the same active set.
 */
#include "ds_shield.h"

#if DS_SOLVER == DS_SOLVER_QP || DS_SOLVER == DS_SOLVER_PROJECTION

#include "daqp.h"

static void ds_qp_settings(DAQPSettings *s) {
    s->primal_tol = 1e-12;
    s->dual_tol = 1e-12;
    s->zero_tol = 1e-11;
    s->pivot_tol = 1e-6;
    s->progress_tol = 1e-14;
    s->cycle_tol = 10;
    s->iter_limit = 1000;
    s->fval_bound = DAQP_INF;
    s->eps_prox = 0.0;
    s->eta_prox = 1e-6;
    s->rho_soft = 1e-6;
    s->rel_subopt = 0.0;
    s->abs_subopt = 0.0;
    s->sing_tol = 3.7e-11;
    s->refactor_tol = 1e-9;
    s->time_limit = 0.0;
}

/* The projection onto the active rows and bounds (solvers.exact.polish); 0 if singular. */
static int ds_polish(struct ds_ldp_mem *m, const double *uh, int n_act, int n_fix, double *u) {
    int r, s, t, j;
    for (j = 0; j < DS_NU; ++j) {
        u[j] = uh[j];
        m->free_[j] = 1;
    }
    for (t = 0; t < n_fix; ++t) {
        j = m->fixed[t];
        if (j < DS_NU) {
            u[j] = ds_lb[j];
            m->free_[j] = 0;
        } else {
            u[j - DS_NU] = ds_ub[j - DS_NU];
            m->free_[j - DS_NU] = 0;
        }
    }
    if (n_act == 0) return 1;
    for (r = 0; r < n_act; ++r) {
        double acc = m->e[m->active[r]];
        for (j = 0; j < DS_NU; ++j) acc += m->g[m->active[r] * DS_NU + j] * u[j];
        m->rhs[r] = -acc;
    }
    for (r = 0; r < n_act; ++r) {
        for (s = 0; s <= r; ++s) {
            double acc = 0.0;
            for (j = 0; j < DS_NU; ++j) {
                if (m->free_[j])
                    acc += m->g[m->active[r] * DS_NU + j] * m->g[m->active[s] * DS_NU + j];
            }
            m->gram[r * (DS_NU + 1) + s] = acc;
        }
    }
    for (r = 0; r < n_act; ++r) {
        for (s = 0; s <= r; ++s) {
            double acc = m->gram[r * (DS_NU + 1) + s];
            for (t = 0; t < s; ++t) acc -= m->gram[r * (DS_NU + 1) + t] * m->gram[s * (DS_NU + 1) + t];
            if (r == s) {
                if (!(acc > 1e-12 * m->gram[r * (DS_NU + 1) + r])) return 0;
                m->gram[r * (DS_NU + 1) + r] = sqrt(acc);
            } else {
                m->gram[r * (DS_NU + 1) + s] = acc / m->gram[s * (DS_NU + 1) + s];
            }
        }
    }
    for (r = 0; r < n_act; ++r) {
        double acc = m->rhs[r];
        for (t = 0; t < r; ++t) acc -= m->gram[r * (DS_NU + 1) + t] * m->y[t];
        m->y[r] = acc / m->gram[r * (DS_NU + 1) + r];
    }
    for (r = n_act - 1; r >= 0; --r) {
        double acc = m->y[r];
        for (t = r + 1; t < n_act; ++t) acc -= m->gram[t * (DS_NU + 1) + r] * m->y[t];
        m->y[r] = acc / m->gram[r * (DS_NU + 1) + r];
    }
    for (j = 0; j < DS_NU; ++j) {
        if (m->free_[j]) {
            double acc = u[j];
            for (r = 0; r < n_act; ++r) acc += m->g[m->active[r] * DS_NU + j] * m->y[r];
            u[j] = acc;
        }
    }
    return 1;
}

static void ds_qp_workspace(struct ds_ldp_mem *m) {
    DAQPWorkspace *w = &m->work;
    memset(w, 0, sizeof *w);
    ds_qp_settings(&m->settings);
    w->n = DS_NU;
    w->m = DS_LDP_NC;
    w->ms = DS_NU;
    w->M = m->g;
    w->dupper = m->dupper;
    w->dlower = m->dlower;
    w->Rinv = NULL;
    w->v = NULL;
    w->sense = m->sense;
    w->scaling = NULL;
    w->RinvD = NULL;
    w->x = m->x;
    w->xold = m->xold;
    w->lam = m->lam;
    w->lam_star = m->lam_star;
    w->u = m->u;
    w->fval = -1;
    w->L = m->L;
    w->D = m->D;
    w->xldl = m->xldl;
    w->zldl = m->zldl;
    w->reuse_ind = 0;
    w->WS = m->ws;
    w->n_active = 0;
    w->iterations = 0;
    w->sing_ind = DAQP_EMPTY_IND;
    w->prox_mask = m->prox_mask;
    w->n_prox = 0;
    w->soft_slack = 0.0;
    w->settings = &m->settings;
    w->bnb = NULL;
    w->nh = 1;
    w->break_points = NULL;
    w->avi = NULL;
    w->eq = NULL;
    w->timer = NULL;
    w->Mu = m->mu;
}

/* The projection of uh (m->g, m->e filled) into u, clipped to the box: 1 if found (the
 * constraints hold up to 1e-9 of their size), 0 if the polytope and the box do not meet. */
int ds_ldp_project(struct ds_ldp_mem *m, const double *uh, double *u) {
    int i, j, k, n_act = 0, n_fix = 0, flag, found = 1;
    for (i = 0; i < DS_M; ++i) {
        if (!isfinite(m->e[i])) return 0;
        for (j = 0; j < DS_NU; ++j) {
            if (!isfinite(m->g[i * DS_NU + j])) return 0;
        }
    }
    ds_qp_workspace(m);
    for (j = 0; j < DS_NU; ++j) {
        m->dlower[j] = isfinite(ds_lb[j]) ? ds_lb[j] - uh[j] : -DAQP_INF;
        m->dupper[j] = isfinite(ds_ub[j]) ? ds_ub[j] - uh[j] : DAQP_INF;
        m->sense[j] = 0;
    }
    for (i = 0; i < DS_M; ++i) {
        double acc = m->e[i];
        for (j = 0; j < DS_NU; ++j) acc += m->g[i * DS_NU + j] * uh[j];
        m->dlower[DS_NU + i] = -acc;
        m->dupper[DS_NU + i] = DAQP_INF;
        m->sense[DS_NU + i] = 0;
    }
    flag = daqp_ldp(&m->work);
    if (flag <= 0) return 0;
    /* the working set, in the order of the Python solver (ascending indices) */
    for (k = 0; k < DS_LDP_NC; ++k) {
        int in_ws = 0, lower = 0;
        for (i = 0; i < m->work.n_active; ++i) {
            if (m->ws[i] == k) {
                in_ws = 1;
                lower = (m->sense[k] & DAQP_LOWER) != 0;
            }
        }
        if (!in_ws) continue;
        if (k < DS_NU) m->fixed[n_fix++] = lower ? k : DS_NU + k;
        else m->active[n_act++] = k - DS_NU;
    }
    for (j = 0; j < DS_NU; ++j) m->uq[j] = uh[j] + m->u[j];
    if (!ds_polish(m, uh, n_act, n_fix, u)) memcpy(u, m->uq, sizeof(double) * DS_NU);
    for (j = 0; j < DS_NU; ++j) u[j] = u[j] < ds_lb[j] ? ds_lb[j] : (u[j] > ds_ub[j] ? ds_ub[j] : u[j]);
    for (i = 0; i < DS_M && found; ++i) {
        double res = m->e[i], scale = 1.0 + fabs(m->e[i]);
        for (j = 0; j < DS_NU; ++j) {
            res += m->g[i * DS_NU + j] * u[j];
            scale += fabs(m->g[i * DS_NU + j]) * fabs(u[j]);
        }
        if (!(res >= -1e-9 * scale)) found = 0;
    }
    return found;
}

#endif
