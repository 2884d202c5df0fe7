/*
 * delayshield native runtime: the capsule (all work memory of one shield instance) and the
 * helpers every runtime part shares.
 *
 * A build is the CasADi-generated ds_model.c, the generated ds_config.h (dimensions, bounds,
 * margin, tolerance, solver settings), ds_status.h (status codes), ds_functions.h/.c (the
 * table of generated functions), ds_parts.h (the runtime parts of this build and their
 * memory) and the handwritten parts:
 *
 *   ds_core.c    capsule life cycle (ds_init/ds_deinit, ds_create/ds_free), the checked
 *                calls of generated functions (ds_call), certification helpers
 *   ds_filter.c  ds_filter (pass-through test, the solver hook, certification), batched
 *   ds_scalar.c  the exact scalar grid search (one input): a solver part
 *   ds_step.c    predictor (eq. 18), nominal, ds_begin/ds_finish/ds_step, Step 2 (ds_reset),
 *                their batched forms and the model/h batches (with a step only)
 *
 * Memory: everything a call writes lives in the capsule (no static state in the runtime), so
 * two capsules can be used from two threads at once; one capsule is used by one thread at a
 * time. The generated functions that keep memory of their own (CasADi's nlpsol, ...) hand
 * out one memory slot per capsule: ds_init checks one out of each (and fails with
 * DS_NO_SLOT, never a crash, when CASADI_MAX_NUM_THREADS slots are in use), ds_deinit gives
 * them back. ds_init/ds_deinit (and ds_create/ds_free) must not run concurrently with each
 * other on capsules of the same build (the generated checkout is not thread-safe).
 *
 * Adding a runtime part (a solver, a fast stage, a loop): write ds_<part>.h (its memory
 * struct and public functions, included through ds_parts.h) and ds_<part>.c (including
 * ds_shield.h), and register it in delayshield/native/sources.py (RUNTIME_PARTS; a solver
 * also in SOLVERS and solver_of). A solver part defines ds_solve (below) when DS_SOLVER
 * selects it. Its memory is c->parts.<part>. A generated function NAME (compiled into the
 * build from the spec) is called as DS_EVAL2(c, NAME, in0, in1, out0) or DS_EVAL1(...): on
 * the capsule's work memory and its own memory slot c->mem[DS_FN_NAME]; a failure sets
 * c->failed, which the public entry points turn into DS_EVAL_FAILED. Public entry points
 * check the capsule (ds_valid) and clear c->failed; internal ones (*_unchecked) do not.
 */
#ifndef DS_CORE_H
#define DS_CORE_H

#include <math.h>
#include <stddef.h>
#include <string.h>

#include "ds_config.h"
#include "ds_status.h"
#include "ds_model.h"
#include "ds_functions.h"
#include "ds_parts.h"

#ifdef __cplusplus
extern "C" {
#endif

#define DS_MAX(a, b) ((a) > (b) ? (a) : (b))
#define DS_CAPSULE_MAGIC 0x64734331u /* "dsC1" */

/* Doubles in one row of each layout (see ds_shield.h). */
#define DS_FOUT (DS_NU + DS_M + 1)
#define DS_BUF (DS_NU * (DS_TAU > 0 ? DS_TAU : 1))
#define DS_OUT (2 * DS_NU + DS_NX + DS_M + 1)

/* All work memory of one shield instance. Allocate it with ds_create (heap) or give ds_init
 * memory of your own (static, stack: no malloc); do not touch its fields. */
typedef struct ds_capsule {
    unsigned magic;                  /* DS_CAPSULE_MAGIC while initialised */
    const struct ds_capsule *self;   /* its own address while initialised (a copy is not) */
    int failed;                      /* a generated function failed during this call */
    int mem[DS_N_FUNCTIONS];         /* memory slot of each generated function */
    const casadi_real *arg[DS_SZ_ARG];
    casadi_real *res[DS_SZ_RES];
    casadi_int iw[DS_SZ_IW];
    casadi_real w[DS_SZ_W];
    struct ds_parts parts;           /* memory of the runtime parts (ds_parts.h) */
} ds_capsule;

/* Entry of the table of generated functions (ds_functions.c). */
typedef int (*ds_eval_fn)(const casadi_real **arg, casadi_real **res, casadi_int *iw,
                          casadi_real *w, int mem);
typedef struct ds_function_entry {
    const char *name;
    ds_eval_fn eval;
    int (*checkout)(void);
    void (*release)(int mem);
    void (*incref)(void);
    void (*decref)(void);
    int n_in, n_out;
} ds_function_entry;
extern const ds_function_entry ds_functions[DS_N_FUNCTIONS];

extern const double ds_lb[DS_NU];
extern const double ds_ub[DS_NU];

/* ---- shared helpers (ds_core.c) ---- */

/* Is c an initialised capsule (the magic and its own address: a byte copy of a capsule, or
 * stale memory, is not one)? */
int ds_valid(const ds_capsule *c);

/* Evaluate the generated function `name` (inputs a0[, a1], output r0) on the capsule's work
 * memory and its memory slot; a non-zero return sets c->failed (the public entry points then
 * return DS_EVAL_FAILED). */
#define DS_EVAL2(c, name, a0, a1, r0) do {                                          \
        (c)->arg[0] = (a0); (c)->arg[1] = (a1); (c)->res[0] = (r0);               \
        if (name((c)->arg, (c)->res, (c)->iw, (c)->w, (c)->mem[DS_FN_##name]))     \
            (c)->failed = 1;                                                        \
    } while (0)
#define DS_EVAL1(c, name, a0, r0) do {                                              \
        (c)->arg[0] = (a0); (c)->res[0] = (r0);                                     \
        if (name((c)->arg, (c)->res, (c)->iw, (c)->w, (c)->mem[DS_FN_##name]))     \
            (c)->failed = 1;                                                        \
    } while (0)

/* psi_r^i(s, u) of every barrier into out (DS_M). */
void ds_psi_all(ds_capsule *c, const double *s, const double *u, double *out);

/* min_i psi_r^i(s, [u]) - DS_MARGIN for one input, NaN (or a failed evaluation) -> -inf. */
double ds_g(ds_capsule *c, const double *s, double u);

/* Minimum that propagates NaN (a NaN psi never certifies an input). */
double ds_min(const double *v, int n);

int ds_within_bounds(const double *u);
int ds_all_finite(const double *v, int n);

/* The one certification rule of the native code: min psi >= DS_MARGIN (pass-through,
 * refined = 0) or >= DS_MARGIN - DS_TOL (a refined answer, refined = 1), inside the bounds. */
int ds_certified(double psi_min, const double *u, int refined);

/* ds_filter without the capsule check and without clearing c->failed (for the other parts). */
int ds_filter_unchecked(ds_capsule *c, const double *s, const double *uh, double *out);

/* ---- the solver hook (defined by the solver part DS_SOLVER selects) ----
 * The nearest input to uh with psi_r >= margin at state s: returns DS_MODIFIED with u
 * written (ds_filter then re-evaluates and certifies it), DS_INFEASIBLE with the best input
 * found in u, DS_FALLBACK when this build has no native solver, or an error status. */
int ds_solve(ds_capsule *c, const double *s, const double *uh, double *u);

#ifdef __cplusplus
}
#endif

#endif
