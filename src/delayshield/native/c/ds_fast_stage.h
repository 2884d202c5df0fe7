/*
 * delayshield: the fast stage in C (the acados capsule pattern), for a control loop of your
 * own (a ros2_control controller, a microcontroller's timer interrupt, the native loop).
 *
 * At sampling instant k (period T, time origin t0) the fast stage
 *   1. releases slot k (ds_fast_release): the input committed to it in time, else the
 *      certified backup chained for it, else the last value (flagged uncertified); apply it
 *      now, in slot k: nothing is applied on arrival;
 *   2. steps (ds_fast_step): predicts xhat(k + tau_s) from the measured x(k) and the inputs
 *      of slots k .. k + tau_s - 1 (eq. 18), takes the freshest proposal for slot
 *      j = k + tau_s (ds_fast_offer), else the compiled backup policy at xhat, else the
 *      proposal held, filters it (eqs. 20-21), commits it to slot j when the commit time is
 *      at most t0 + j T (else the commit is refused and slot j releases its backup), and
 *      chains DS_FAST_BACKUPS certified backups for the following slots.
 *
 *   static ds_capsule stage;                       (or ds_create(&ptr) ... ds_free(ptr))
 *   double rel[DS_REL_SIZE], rec[DS_REC_SIZE];
 *   if (ds_init(&stage) != DS_OK) ...
 *   if (ds_fast_init(&stage, T, x0, u0) != DS_OK) ...   Step 2 from x0
 *   ds_fast_start(&stage, t0);
 *   for (k = 0;; ++k) {                             at t0 + k T:
 *       read x;
 *       ds_fast_release(&stage, k, rel); apply(rel + DS_REL_U);
 *       if (a proposal arrived) ds_fast_offer(&stage, slot, start, 1, u);
 *       status = ds_fast_step(&stage, k, x, now, -1.0, 0.0, rec);
 *   }
 *
 * ds_fast_update does release (calling an optional apply callback at once), offer and step
 * in one call. Records are flat double arrays; ds_fast_config.h names their fields
 * (DS_REC_*, DS_REL_*) and the codes of their sources (DS_SRC_*, DS_REL_INITIAL, ...).
 * Every input the stage releases or commits is certified or flagged (certified = 0).
 *
 * Times are seconds on the caller's clock (CLOCK_MONOTONIC for the native loop). A duration
 * < 0 asks the stage to measure its own (CLOCK_MONOTONIC; 0 with -DDS_FAST_NO_CLOCK).
 *
 * Status (ds_status.h): DS_OK; DS_INFEASIBLE when the shield found no permissive input and
 * the build raises on infeasibility (nothing committed; rec holds the best input); DS_FALLBACK
 * when the build has no native solver for an active step (nothing committed: the caller
 * filters and commits with ds_fast_commit); DS_BAD_STATE for a non-finite state or
 * prediction; DS_BAD_NOMINAL for a non-finite policy (after the commit when the backup
 * policy was not finite in the chain; before it, nothing committed, for a paper-mode build
 * with DS_FAST_POLICY_RAISE); DS_BAD_ARGUMENT for a call out of order (release k before
 * k - 1, step k before release k, a slot committed twice, before ds_fast_init).
 *
 * The shield acts at xhat; a build of the existing method (Prop. 1, the augmented shield
 * state) acts at [x(k), inputs of slots k .. k + tau_s - 1] and has no backup chain or
 * ds_fast_init. A build of the uncompensated controller predicts over 0 steps (xhat = x).
 */
#ifndef DS_FAST_STAGE_H
#define DS_FAST_STAGE_H

#include "ds_shield.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Doubles in a step record and in a release record. */
int ds_fast_record_size(void);
int ds_fast_release_size(void);

/* Step 2 from x0: chained-permissive inputs for slots 0 .. tau_s - 1 and DS_FAST_BACKUPS
 * backups, each the shielded policy input (the compiled policy, else the constant u0) at the
 * state the model reaches; DS_NOT_IN_SAFE_SET when x0 is not in C_hat, DS_INFEASIBLE when a
 * chained input has no permissive input (under DS_FAST_RAISE). */
int ds_fast_init(ds_capsule *c, double period, const double *x0, const double *u0);

/* Step 2 computed elsewhere: inputs ((tau_s + DS_FAST_BACKUPS) x NU, row-major: the slots,
 * then the backups), whether the slots are certified, each backup's flag, the held proposal. */
int ds_fast_load(ds_capsule *c, double period, const double *inputs, int certified,
                 const int *backup_certified, const double *held);

/* The time origin: slot j is released at t0 + j T. */
int ds_fast_start(ds_capsule *c, double t0);

/* Offer a plan of `rows` inputs (row-major) for slots slot .. slot + rows - 1 from a
 * computation started at instant `start` (the latest start wins each slot). */
int ds_fast_offer(ds_capsule *c, long long slot, long long start, int rows, const double *plan);

/* One entry of such a plan: the input for `slot`, entry `index` of its plan (a plan sent
 * entry by entry, in order, is offered as a whole). */
int ds_fast_offer_entry(ds_capsule *c, long long slot, long long start, int index,
                        const double *u);

/* Release slot k (slots in order); rel: DS_REL_SIZE doubles. */
int ds_fast_release(ds_capsule *c, long long k, double *rel);

/* The fast stage of instant k after ds_fast_release(k): x (NX) measured at clock time now;
 * the commit time is now + extra + (duration, or the measured one when duration < 0);
 * rec: DS_REC_SIZE doubles. */
int ds_fast_step(ds_capsule *c, long long k, const double *x, double now, double duration,
                 double extra, double *rec);

/* Release k (apply(ctx, k, u, certified) called at once when apply is not NULL; the input
 * also written to command, NU doubles), offer `proposal` (NU, or NULL) for proposal_slot
 * with start k, then ds_fast_step with a measured duration (rec may be NULL). */
typedef void (*ds_fast_apply_fn)(void *ctx, long long slot, const double *u, int certified);
int ds_fast_update(ds_capsule *c, long long k, const double *x, const double *proposal,
                   long long proposal_slot, double now, double *command, double *rec,
                   ds_fast_apply_fn apply, void *ctx);

/* The proposal held for a slot (1 and u, its start and plan index written; start and index
 * may be NULL), else 0; and the input a slot will release as things stand (DS_OK, u
 * written). */
int ds_fast_peek(ds_capsule *c, long long slot, double *u, long long *start, int *index);
int ds_fast_planned(ds_capsule *c, long long slot, double *u);

/* Commit u to slot k + tau_s (certified or flagged) after ds_fast_step(k) returned
 * DS_INFEASIBLE or DS_FALLBACK (an input the caller filtered itself, e.g. with a solver this
 * build does not have): at clock time `at`, refused after the slot's release time, backups
 * chained from rec's x_predicted as ds_fast_step does. */
int ds_fast_commit(ds_capsule *c, long long k, const double *u, int certified, double at,
                   double *rec);

/* eq. 18 for instant k (the next slot to release, or the one released last): xhat(k + tau_s)
 * from x and the inputs of slots k .. k + tau_s - 1 as things stand, into xh (NX). */
int ds_fast_predict_state(ds_capsule *c, long long k, const double *x, double *xh);

/* The inputs slots next .. next + tau_s - 1 will release as things stand (next: the next
 * slot to release), NU x tau_s column-major: the inputs in flight. */
int ds_fast_inflight(ds_capsule *c, double *u);

/* Paper mode: use the compiled nominal (on, the default) or, off, the proposals offered
 * (else the proposal held), as a build without a policy does. Kept across ds_fast_load. */
int ds_fast_use_policy(ds_capsule *c, int on);

/* Bound calls, for callers that pay per argument (Python's ctypes): ds_fast_bind keeps the
 * caller's buffers (io: DS_IO_SIZE doubles with the arguments, see ds_fast_config.h; rec,
 * rel: records; offer: the inbox of staged offers), then each call takes only the capsule.
 * The buffers must outlive the binding (ds_fast_bind(c, NULL, NULL, NULL, NULL) unbinds).
 *
 * Staged offers: io[DS_IO_OFFERS] entries in the inbox (io[DS_IO_INBOX] doubles), each
 * slot, start, rows and rows x NU inputs; every bound call below but release hands them over
 * (ds_fast_offer, in order) before it does anything else, and resets the count (to -1 when an
 * offer failed: its status is returned, the later entries are dropped).
 *
 *   ds_fast_release_io   release io[DS_IO_K]
 *   ds_fast_offer_io     hand the staged offers over
 *   ds_fast_step_io      ds_fast_step(io[K], io + X, io[NOW], io[DURATION], io[EXTRA])
 *   ds_fast_advance_io   the paper's controller on a virtual clock with zero compute time:
 *                        release the next slot k, then ds_fast_step(k) at t0 + k T with a
 *                        zero duration (x in io + DS_IO_X); a failure changes nothing (the
 *                        release is undone, the instant's own proposal dropped)
 *   ds_fast_begin_io     predict xhat(k + tau_s) for the next instant k into rec's
 *                        x_predicted, nothing released (for a nominal that runs in between;
 *                        it stages its proposal and calls ds_fast_advance_io)
 *   ds_fast_commit_io    after a failed ds_fast_advance_io (DS_INFEASIBLE, DS_FALLBACK):
 *                        release the next slot k and ds_fast_commit(k, io + DS_IO_U,
 *                        io[DS_IO_CERTIFIED], t0 + k T) */
int ds_fast_bind(ds_capsule *c, double *io, double *rec, double *rel, double *offer);
int ds_fast_release_io(ds_capsule *c);
int ds_fast_step_io(ds_capsule *c);
int ds_fast_offer_io(ds_capsule *c);
int ds_fast_advance_io(ds_capsule *c);
int ds_fast_begin_io(ds_capsule *c);
int ds_fast_commit_io(ds_capsule *c);

/* CLOCK_MONOTONIC in seconds (0 with -DDS_FAST_NO_CLOCK). */
double ds_fast_now(void);

#ifdef __cplusplus
}
#endif

#endif
