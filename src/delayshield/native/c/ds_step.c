/*
 * delayshield native runtime, the controller step: predictor (eq. 18), nominal controller,
 * shield (Steps 3-5), Step 2 (chained-permissive initial inputs), their batched forms and
 * the model/h batches used by vectorised rollouts. Compiled only for a step (DS_HAS_STEP).
 */
#include "ds_shield.h"

#if DS_HAS_STEP

int ds_predict_state(ds_capsule *c, const double *x, const double *buf, double *xhat) {
    if (!ds_valid(c)) return DS_BAD_ARGUMENT;
    c->failed = 0;
    DS_EVAL2(c, ds_predict, x, buf, xhat);
    return c->failed ? DS_EVAL_FAILED : DS_OK;
}

void ds_push(double *buf, const double *u) {
#if DS_TAU > 0
    memmove(buf, buf + DS_NU, sizeof(double) * DS_NU * (DS_TAU - 1));
    memcpy(buf + DS_NU * (DS_TAU - 1), u, sizeof(double) * DS_NU);
#else
    (void)buf;
    (void)u;
#endif
}

#if DS_HAS_NOMINAL && !DS_AUGMENTED
static double ds_levels_min(ds_capsule *c, const double *x) {
    double out = NAN;
    DS_EVAL1(c, ds_levels, x, &out);
    return out;
}
#endif

#if DS_HAS_NOMINAL
static int ds_nominal_at(ds_capsule *c, const double *xhat, double *uh) {
    int i;
    for (i = 0; i < DS_NU; ++i) uh[i] = NAN;
    DS_EVAL1(c, ds_nominal, xhat, uh);
    return ds_all_finite(uh, DS_NU);
}
#endif

static int ds_begin_unchecked(ds_capsule *c, const double *x, const double *buf, double *out) {
    double *xhat = out + 2 * DS_NU;
    if (!ds_all_finite(x, DS_NX)) return DS_BAD_STATE;
    DS_EVAL2(c, ds_predict, x, buf, xhat);
    if (c->failed) return DS_EVAL_FAILED;
    return ds_all_finite(xhat, DS_NX) ? DS_PASS : DS_BAD_STATE;
}

int ds_begin(ds_capsule *c, const double *x, const double *buf, double *out) {
    if (!ds_valid(c)) return DS_BAD_ARGUMENT;
    c->failed = 0;
    return ds_begin_unchecked(c, x, buf, out);
}

static int ds_finish_unchecked(ds_capsule *c, const double *x, double *buf, double *out) {
    double *uh = out + DS_NU, *xhat = out + 2 * DS_NU;
    double filt[DS_FOUT];
    int status;
    if (!ds_all_finite(uh, DS_NU)) return DS_BAD_NOMINAL;
#if DS_AUGMENTED
    {
        double s[DS_NS];
        memcpy(s, x, sizeof(double) * DS_NX);
        memcpy(s + DS_NX, buf, sizeof(double) * DS_NU * DS_TAU);
        (void)xhat;
        status = ds_filter_unchecked(c, s, uh, filt);
    }
#else
    (void)x;
    status = ds_filter_unchecked(c, xhat, uh, filt);
#endif
    if (status > DS_INFEASIBLE) return status; /* filt not written */
    memcpy(out, filt, sizeof(double) * DS_NU);
    memcpy(out + 2 * DS_NU + DS_NX, filt + DS_NU, sizeof(double) * (DS_M + 1));
    if (status <= DS_MODIFIED) ds_push(buf, out);
    return status;
}

int ds_finish(ds_capsule *c, const double *x, double *buf, double *out) {
    if (!ds_valid(c)) return DS_BAD_ARGUMENT;
    c->failed = 0;
    return ds_finish_unchecked(c, x, buf, out);
}

#if DS_HAS_NOMINAL
int ds_step(ds_capsule *c, const double *x, double *buf, double *out) {
    int status;
    if (!ds_valid(c)) return DS_BAD_ARGUMENT;
    c->failed = 0;
    status = ds_begin_unchecked(c, x, buf, out);
    if (status) return status;
    if (!ds_nominal_at(c, out + 2 * DS_NU, out + DS_NU))
        return c->failed ? DS_EVAL_FAILED : DS_BAD_NOMINAL;
    return ds_finish_unchecked(c, x, buf, out);
}

int ds_step_batch(ds_capsule *c, int n, const double *X, double *BUF, double *OUT,
                  int *status, const int *alive) {
    int k;
    if (!ds_valid(c) || n < 0) return DS_BAD_ARGUMENT;
    for (k = 0; k < n; ++k) {
        if (alive[k])
            status[k] = ds_step(c, X + (size_t)k * DS_NX, BUF + (size_t)k * DS_BUF,
                                OUT + (size_t)k * DS_OUT);
    }
    return DS_OK;
}

#if !DS_AUGMENTED
static int ds_reset_unchecked(ds_capsule *c, const double *x0, double *inputs) {
    double x[DS_NX], xn[DS_NX], uh[DS_NU], filt[DS_FOUT];
    int k;
    if (!ds_all_finite(x0, DS_NX)) return DS_BAD_STATE;
    if (!(ds_levels_min(c, x0) >= 0.0)) return c->failed ? DS_EVAL_FAILED : DS_NOT_IN_SAFE_SET;
    memcpy(x, x0, sizeof(double) * DS_NX);
    for (k = 0; k < DS_CHAIN; ++k) {
        int status;
        if (!ds_nominal_at(c, x, uh)) return c->failed ? DS_EVAL_FAILED : DS_BAD_NOMINAL;
        status = ds_filter_unchecked(c, x, uh, filt);
        if (status > DS_INFEASIBLE) return status; /* filt not written */
        memcpy(inputs + k * DS_NU, filt, sizeof(double) * DS_NU);
        if (status > DS_MODIFIED) return status;
        DS_EVAL2(c, ds_f, x, filt, xn);
        if (c->failed) return DS_EVAL_FAILED;
        memcpy(x, xn, sizeof(double) * DS_NX);
    }
    return DS_PASS;
}

int ds_reset(ds_capsule *c, const double *x0, double *inputs) {
    if (!ds_valid(c)) return DS_BAD_ARGUMENT;
    c->failed = 0;
    return ds_reset_unchecked(c, x0, inputs);
}

int ds_reset_batch(ds_capsule *c, int n, const double *X0, double *INPUTS, int *status) {
    int k;
    if (!ds_valid(c) || n < 0) return DS_BAD_ARGUMENT;
    for (k = 0; k < n; ++k) {
        c->failed = 0;
        status[k] = ds_reset_unchecked(c, X0 + (size_t)k * DS_NX,
                                       INPUTS + (size_t)k * DS_NU * (DS_CHAIN > 0 ? DS_CHAIN : 1));
    }
    return DS_OK;
}
#endif
#endif

int ds_f_batch(ds_capsule *c, int n, const double *X, const double *U, double *XN) {
    int k;
    if (!ds_valid(c) || n < 0) return DS_BAD_ARGUMENT;
    c->failed = 0;
    for (k = 0; k < n; ++k)
        DS_EVAL2(c, ds_f, X + (size_t)k * DS_NX, U + (size_t)k * DS_NU, XN + (size_t)k * DS_NX);
    return c->failed ? DS_EVAL_FAILED : DS_OK;
}

int ds_h_batch(ds_capsule *c, int n, const double *X, double *H) {
    int k;
    if (!ds_valid(c) || n < 0) return DS_BAD_ARGUMENT;
    c->failed = 0;
    for (k = 0; k < n; ++k) DS_EVAL1(c, ds_h, X + (size_t)k * DS_NX, H + k);
    return c->failed ? DS_EVAL_FAILED : DS_OK;
}

#endif
