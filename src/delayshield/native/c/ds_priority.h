/* delayshield native runtime: memory of the one-input lexicographic best effort
 * (ds_priority.c). */
#ifndef DS_PRIORITY_H
#define DS_PRIORITY_H

#include "ds_config.h"

struct ds_priority_mem {
    double v[DS_M];                 /* psi_r^i at one input (NaN -> -inf) */
    double score[DS_LEX1_GROUPS];   /* smallest psi_r of each group there */
    double best_v[DS_LEX1_GROUPS];  /* per group: the largest score over the grid points */
    int best_i[DS_LEX1_GROUPS];     /*   that keep every higher group >= margin, and where */
    double key_a[DS_LEX1_GROUPS], key_b[DS_LEX1_GROUPS];
};

/* The end of a one-input solver when the barriers have priorities (ds_scalar.c, ds_closed.c):
 * a found answer u (status DS_MODIFIED) that certifies is the answer; otherwise u becomes
 * the lexicographic best effort from u (as Shield._project and Shield._best_effort). */
struct ds_capsule;
int ds_priority_finish(struct ds_capsule *c, const double *x, const double *uh, double *u,
                       int status);

#endif
