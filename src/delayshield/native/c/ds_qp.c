/*
 * delayshield native runtime, solver part: the exact Euclidean projection of u_H onto
 * {u | a_i(x) + g_i(x)^T u >= margin (all i), lb <= u <= ub} for several inputs, every
 * barrier affine in u (the twin of AffineProjectionSolver in delayshield/solvers/exact.py):
 * the coefficients from the generated psi_coefficients, the projection by ds_ldp.c (DAQP),
 * certified; no projection or an uncertified one: the lexicographic best effort. Its memory
 * is c->parts.qp (ds_qp.h).
 */
#include "ds_shield.h"

#if DS_SOLVER == DS_SOLVER_QP

int ds_ldp_project(struct ds_ldp_mem *m, const double *uh, double *u);

int ds_solve(ds_capsule *c, const double *x, const double *uh, double *u) {
    struct ds_qp_mem *q = &c->parts.qp;
    struct ds_ldp_mem *m = &c->parts.ldp;
    int i, j;
    DS_EVAL1(c, psi_coefficients, x, q->coef);
    if (c->failed) return DS_EVAL_FAILED;
    for (i = 0; i < DS_M; ++i) {
        m->e[i] = q->coef[i * (DS_NU + 1)] - DS_MARGIN;
        for (j = 0; j < DS_NU; ++j) m->g[i * DS_NU + j] = q->coef[i * (DS_NU + 1) + 1 + j];
    }
    if (ds_ldp_project(m, uh, u)) return ds_finish_solve(c, x, u, 1);
    for (j = 0; j < DS_NU; ++j)
        u[j] = uh[j] < ds_lb[j] ? ds_lb[j] : (uh[j] > ds_ub[j] ? ds_ub[j] : uh[j]);
    return ds_finish_solve(c, x, u, 0);
}

#endif
