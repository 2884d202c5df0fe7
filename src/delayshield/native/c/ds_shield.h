/*
 * delayshield: the public C interface of a generated shield (the acados capsule pattern).
 *
 * Every call takes a capsule, which owns all work memory of one shield instance:
 *
 *   hosted (malloc):                      firmware (no malloc: compile with -DDS_NO_MALLOC):
 *     ds_capsule *c;                        static ds_capsule c;
 *     if (ds_create(&c) != DS_OK) ...       if (ds_init(&c) != DS_OK) ...
 *     status = ds_filter(c, s, uh, out);    status = ds_filter(&c, s, uh, out);
 *     ds_free(c);                           ds_deinit(&c);
 *
 * ds_capsule_size() is sizeof(ds_capsule) for callers that allocate it themselves. One
 * capsule is used by one thread at a time; separate capsules are independent. ds_init and
 * ds_create can fail (DS_NO_SLOT when a generated function has no free memory slot: raise
 * CASADI_MAX_NUM_THREADS, default 1, to use several capsules of a build that contains
 * functions with memory such as CasADi's nlpsol; DS_NO_MEMORY when malloc fails).
 *
 * Life cycle of a capsule: uninitialised -> ds_init (or ds_create) -> live -> ds_deinit (or
 * ds_free) -> uninitialised. A live capsule owns one memory slot of every generated
 * function that has memory; ds_deinit gives them back. Give ds_init zeroed memory (static
 * storage is zeroed) or a capsule that ds_deinit released. ds_init on a live capsule does
 * nothing and answers DS_OK (it takes no second slot and keeps the capsule's memory: to
 * start afresh, ds_deinit then ds_init); ds_deinit on an uninitialised capsule does
 * nothing. A capsule is tied to its address: a byte copy is not a live capsule (every call
 * on it answers DS_BAD_ARGUMENT), so move the pointer, never the struct. Free with ds_free
 * only what ds_create made. The calls that check out and give back slots (ds_init,
 * ds_deinit, ds_create, ds_free) must not run concurrently on capsules of one build.
 *
 * Status codes: ds_status.h (DS_PASS and DS_MODIFIED are certified). Certified means
 * min_i psi_r^i >= DS_MARGIN (pass-through) or >= DS_MARGIN - DS_TOL (a refined answer),
 * NaN never certifying, and the input inside the bounds.
 *
 * Layouts (doubles):
 *   ds_filter out  = [u (NU), psi_r^i (M), min_i psi_r^i (1)]           (DS_FOUT)
 *   ds_step   out  = [u (NU), u_H (NU), x_hat (NX), psi_r^i (M), min_i psi_r^i (1)]  (DS_OUT)
 *   buf            = NU x TAU, column-major, oldest input first           (DS_BUF)
 *   batches: n rows of the above, row-major (row k at k * row size)
 */
#ifndef DS_SHIELD_H
#define DS_SHIELD_H

#include "ds_core.h"

#ifdef __cplusplus
extern "C" {
#endif

const char *ds_signature(void);

/* ---- the capsule ---- */
size_t ds_capsule_size(void);
int ds_init(ds_capsule *c);
void ds_deinit(ds_capsule *c);
#ifndef DS_NO_MALLOC
int ds_create(ds_capsule **out);
void ds_free(ds_capsule *c);
#endif

/* ---- the shield at state s (DS_NS) for the candidate uh (DS_NU) ---- */
int ds_filter(ds_capsule *c, const double *s, const double *uh, double *out);
/* n states S (n x DS_NS) and candidates UH (n x DS_NU): OUT (n x DS_FOUT), status (n). */
int ds_filter_batch(ds_capsule *c, int n, const double *S, const double *UH, double *OUT,
                    int *status);

/* ---- any generated function by name (arguments and results dense, as CasADi's) ---- */
int ds_function_count(void);
int ds_function_index(const char *name); /* -1 if there is none of that name */
int ds_function_arity(int index, int *n_in, int *n_out);
int ds_call(ds_capsule *c, int index, const double *const *arg, double *const *res);

#if DS_HAS_STEP
/* x_hat (eq. 18) from the measured x and the buffer. */
int ds_predict_state(ds_capsule *c, const double *x, const double *buf, double *xhat);
/* Shift u into the buffer (the oldest input leaves). */
void ds_push(double *buf, const double *u);
/* Step 3 alone: out's x_hat = the prediction from x and buf (DS_PASS, or DS_BAD_STATE). */
int ds_begin(ds_capsule *c, const double *x, const double *buf, double *out);
/* Step 5 after a nominal input computed elsewhere: filter out's u_H (at out's x_hat, or at
 * [x, buf] for the augmented system), write u and psi, push u into buf when certified. */
int ds_finish(ds_capsule *c, const double *x, double *buf, double *out);
/* The model's step and min_i h_i over n states (row-major), for vectorised rollouts. */
int ds_f_batch(ds_capsule *c, int n, const double *X, const double *U, double *XN);
int ds_h_batch(ds_capsule *c, int n, const double *X, double *H);
#if DS_HAS_NOMINAL
/* One controller step (Steps 3-5); buf is updated in place when certified. */
int ds_step(ds_capsule *c, const double *x, double *buf, double *out);
/* ds_step for n rollouts; rows with alive[k] == 0 are skipped; status[k] per row. */
int ds_step_batch(ds_capsule *c, int n, const double *X, double *BUF, double *OUT,
                  int *status, const int *alive);
#if !DS_AUGMENTED
/* Step 2: inputs (NU x CHAIN, column-major) u(-CHAIN..-1), each the shielded nominal input
 * at the state the model reaches from x0 after the earlier ones, so that [x0, inputs] lies
 * in C_hat_tau (eq. 15). DS_PASS when all are certified; DS_NOT_IN_SAFE_SET when x0 is not
 * in C_hat; otherwise the failing input's status (inputs then holds the chain up to it). */
int ds_reset(ds_capsule *c, const double *x0, double *inputs);
int ds_reset_batch(ds_capsule *c, int n, const double *X0, double *INPUTS, int *status);
#endif
#endif
#endif

#ifdef __cplusplus
}
#endif

#endif
