/* delayshield native runtime: memory of the exact scalar grid search (ds_scalar.c). */
#ifndef DS_SCALAR_H
#define DS_SCALAR_H

#include "ds_config.h"

struct ds_scalar_mem {
    double grid[DS_GRID];    /* the grid, the clipped u_H inserted */
    double vals[DS_GRID];    /* g at the grid points sampled so far */
    char known[DS_GRID];     /* 0 not sampled, 2 sampled by a block, 1 visited */
    char is_peak[DS_GRID];   /* a refined negative local maximum */
    double peak_u[DS_GRID];
    double peak_g[DS_GRID];
    int have;                /* an answer was found */
    double found, best_dist, uh;
};

#endif
