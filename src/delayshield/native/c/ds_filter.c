/*
 * delayshield native runtime, the shield (eqs. 20-21): keep u_H if it is permissive, else
 * ask the solver part for the nearest permissive input and certify it.
 */
#include "ds_shield.h"

#if DS_SOLVER == DS_SOLVER_NONE
/* No native solver in this build: the caller solves (DS_FALLBACK). */
int ds_solve(ds_capsule *c, const double *s, const double *uh, double *u) {
    (void)c;
    (void)s;
    (void)uh;
    (void)u;
    return DS_FALLBACK;
}
#endif

int ds_filter_unchecked(ds_capsule *c, const double *s, const double *uh, double *out) {
    double *u = out, *psi = out + DS_NU, *pmin = out + DS_NU + DS_M;
    int status;
    if (!ds_all_finite(s, DS_NS)) return DS_BAD_STATE;
    if (!ds_all_finite(uh, DS_NU)) return DS_BAD_NOMINAL;
    ds_psi_all(c, s, uh, psi);
    *pmin = ds_min(psi, DS_M);
    if (c->failed) return DS_EVAL_FAILED;
    if (ds_certified(*pmin, uh, 0)) {
        memcpy(u, uh, sizeof(double) * DS_NU);
        return DS_PASS;
    }
    status = ds_solve(c, s, uh, u);
    if (status == DS_FALLBACK) {
        memcpy(u, uh, sizeof(double) * DS_NU);
        return DS_FALLBACK;
    }
    if (c->failed) return DS_EVAL_FAILED;
    if (status != DS_MODIFIED && status != DS_INFEASIBLE) return status;
    ds_psi_all(c, s, u, psi);
    *pmin = ds_min(psi, DS_M);
    if (c->failed) return DS_EVAL_FAILED;
    if (status == DS_MODIFIED && ds_certified(*pmin, u, 1)) return DS_MODIFIED;
    return DS_INFEASIBLE;
}

int ds_filter(ds_capsule *c, const double *s, const double *uh, double *out) {
    if (!ds_valid(c) || s == NULL || uh == NULL || out == NULL) return DS_BAD_ARGUMENT;
    c->failed = 0;
    return ds_filter_unchecked(c, s, uh, out);
}

int ds_filter_batch(ds_capsule *c, int n, const double *S, const double *UH, double *OUT,
                    int *status) {
    int k;
    if (!ds_valid(c) || n < 0 || (n > 0 && (S == NULL || UH == NULL || OUT == NULL ||
                                            status == NULL)))
        return DS_BAD_ARGUMENT;
    for (k = 0; k < n; ++k) {
        c->failed = 0;
        status[k] = ds_filter_unchecked(c, S + (size_t)k * DS_NS, UH + (size_t)k * DS_NU,
                                        OUT + (size_t)k * DS_FOUT);
    }
    return DS_OK;
}
