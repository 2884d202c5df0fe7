/* delayshield native runtime: memory of the multi-start local solver (ds_multistart.c). */
#ifndef DS_MULTISTART_H
#define DS_MULTISTART_H

#include "ds_config.h"

#define DS_MS_MAX_STARTS (DS_MS_CORNERS + 2)

struct ds_multistart_mem {
    double p[DS_NS + DS_NU];
    double lbg[DS_M], ubg[DS_M], lam_x0[DS_NU], lam_g0[DS_M];
    double x0[DS_NU];
    double out_x[DS_NU], out_f, out_g[DS_M], out_lam_x[DS_NU], out_lam_g[DS_M];
    double out_lam_p[DS_NS + DS_NU];
    double starts[DS_MS_MAX_STARTS][DS_NU];
    double cand[DS_NU], g[DS_M], best[DS_NU], most[DS_NU];
};

#endif
