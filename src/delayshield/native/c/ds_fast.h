/* delayshield native runtime: memory of the fast stage (ds_fast.c), a part of the capsule.
 *
 * The actuator's slots and certified backups are rings indexed by slot number modulo
 * DS_FAST_RING (a power of two larger than tau_s + backup_chain + 1: every slot alive at
 * once fits); the proposal table is a ring of DS_FAST_PLAN entries. An entry is valid for
 * slot s when its `slot` field equals s. */
#ifndef DS_FAST_H
#define DS_FAST_H

#include "ds_config.h"
#include "ds_fast_config.h"

struct ds_fast_entry {
    long long slot;          /* the slot this entry is for; -1: empty */
    long long start;         /* proposals: the instant the computation started */
    int kind;                /* slots: DS_REL_INITIAL or DS_REL_COMMITTED; proposals: index */
    int certified;
    double u[DS_NU];
};

struct ds_fast_mem {
    unsigned magic;          /* DS_FAST_MAGIC once loaded (Step 2) */
    int started;             /* the time origin is set */
    double period, t0;
    long long next_release;  /* the next slot to release */
    long long next_commit;   /* the first slot whose commit has not run */
    int have_last;
    double last_u[DS_NU];    /* the last released input */
    double held_u[DS_NU];    /* the proposal held when a slot has none */
    long long held_start;
    int policy_off;          /* the compiled nominal is not used (ds_fast_use_policy) */
    struct ds_fast_entry slots[DS_FAST_RING];
    struct ds_fast_entry backups[DS_FAST_RING];
    struct ds_fast_entry proposals[DS_FAST_PLAN];
    double plan[DS_NU * DS_FAST_TAU]; /* inputs of slots k .. k + tau_s - 1, column-major */
    double *io, *rec, *rel;  /* the caller's buffers of the bound calls (or NULL) */
    double *offer;           /* the caller's inbox of staged offers (or NULL) */
};

#endif
