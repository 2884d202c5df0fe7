/* delayshield native runtime: memory of the exact scalar grid search (ds_scalar.c). */
#ifndef DS_SCALAR_H
#define DS_SCALAR_H

#include "ds_config.h"

struct ds_scalar_mem {
    /* the grid: DS_GRID - 1 uniform points on [lo, hi] (the last one hi itself) with the
       clipped u_H inserted at index cidx; point i is computed from i (ds_grid_at) */
    double lo, hi, step, uclip;
    int cidx;
    double pts[DS_GRID];     /* the grid points sampled so far (ds_grid_at of each) */
    double vals[DS_GRID];    /* g at the grid points sampled so far */
    char known[DS_GRID];     /* 0 not sampled, 2 sampled by a block, 1 visited */
    char is_peak[DS_GRID];   /* a refined negative local maximum */
    double peak_u[DS_GRID];
    double peak_g[DS_GRID];
    int have;                /* an answer was found */
    double found, best_dist, uh;
};

/* golden-section search for a maximum of fn(c, x, u, arg) on [a, b] (ds_scalar.c) */
struct ds_capsule;
typedef double (*ds_objective)(struct ds_capsule *c, const double *x, double u, int arg);
double ds_golden(struct ds_capsule *c, const double *x, double a, double b, ds_objective fn,
                 int arg, double *g_out);

#endif
