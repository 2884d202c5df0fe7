/* delayshield native runtime: memory of the lexicographic best effort (ds_lexicographic.c). */
#ifndef DS_LEXICOGRAPHIC_H
#define DS_LEXICOGRAPHIC_H

#include "ds_config.h"

#define DS_LEX_STARTS 7 /* the stage's best, clip(start), the box centre, 4 corners */

struct ds_lexicographic_mem {
    double p[DS_NS + DS_M];
    double lbx[DS_NU + 1], ubx[DS_NU + 1], lbg[DS_M], ubg[DS_M];
    double lam_x0[DS_NU + 1], lam_g0[DS_M];
    double x0[DS_NU + 1];
    double out_x[DS_NU + 1], out_f, out_g[DS_M], out_lam_x[DS_NU + 1], out_lam_g[DS_M];
    double out_lam_p[DS_NS + DS_M];
    double v[DS_M];
    double best[DS_NU], stage[DS_NU], cand[DS_NU], start[DS_NU];
    double starts[DS_LEX_STARTS][DS_NU];
    double key_a[DS_N_GROUPS], key_b[DS_N_GROUPS];
};

/* Shared by the several-input solver parts (defined in ds_lexicographic.c). */
struct ds_capsule;
int ds_finish_solve(struct ds_capsule *c, const double *x, double *u, int found);
int ds_best_effort(struct ds_capsule *c, const double *x, const double *start, double *u);

#endif
