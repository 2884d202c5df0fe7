/*
 * delayshield native runtime: the batched calls of a vector environment (ds_vector.c).
 *
 * A vector environment of n sub-environments keeps, per row, the state x (DS_NX) and the
 * buffer of the DS_TAU inputs committed and not yet applied (DS_BUF doubles, oldest input
 * first, as ds_predict_state reads it). ds_predict_batch gives every row's x_hat (eq. 18) in
 * one call; the filter at those states is ds_filter_batch, the model's step (Step 2's
 * chain) ds_f_batch. Compiled with a step (DS_HAS_STEP).
 */
#ifndef DS_VECTOR_H
#define DS_VECTOR_H

#include "ds_shield.h"

#ifdef __cplusplus
extern "C" {
#endif

#if DS_HAS_STEP
/* x_hat of n rows: X (n x DS_NX), BUF (n x DS_BUF), XHAT (n x DS_NX), row-major. DS_OK, or
 * DS_EVAL_FAILED when the prediction of a row could not be evaluated (its XHAT row is
 * then NaN; the other rows are written), DS_BAD_ARGUMENT for a bad capsule or n < 0. */
int ds_predict_batch(ds_capsule *c, int n, const double *X, const double *BUF, double *XHAT);
#endif

#ifdef __cplusplus
}
#endif

#endif
