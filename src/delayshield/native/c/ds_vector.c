/*
 * delayshield native runtime, the batched calls of a vector environment (see ds_vector.h):
 * the predictor (eq. 18) for n rows in one call, the same generated ds_predict as
 * ds_predict_state row by row.
 */
#include "ds_vector.h"

#if DS_HAS_STEP

int ds_predict_batch(ds_capsule *c, int n, const double *X, const double *BUF, double *XHAT) {
    int k, failed = 0;
    if (!ds_valid(c) || n < 0) return DS_BAD_ARGUMENT;
    for (k = 0; k < n; ++k) {
        double *xhat = XHAT + (size_t)k * DS_NX;
        c->failed = 0;
        DS_EVAL2(c, ds_predict, X + (size_t)k * DS_NX, BUF + (size_t)k * DS_BUF, xhat);
        if (c->failed) {
            int i;
            for (i = 0; i < DS_NX; ++i) xhat[i] = NAN;
            failed = 1;
        }
    }
    c->failed = 0;
    return failed ? DS_EVAL_FAILED : DS_OK;
}

#endif
