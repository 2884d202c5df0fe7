/* delayshield native runtime: memory of the sequential projection (ds_projection.c). */
#ifndef DS_PROJECTION_H
#define DS_PROJECTION_H

#include "ds_config.h"

#define DS_PJ_MAX_STARTS (DS_MS_CORNERS + 2)

struct ds_projection_mem {
    double psi[DS_M], jac[DS_M * DS_NU]; /* the linearisation (jac column-major) */
    double u[DS_NU], next[DS_NU], g[DS_M];
    double best[DS_NU], most[DS_NU];
    double starts[DS_PJ_MAX_STARTS][DS_NU];
};

#endif
