/* delayshield native runtime: the exact projection onto a polytope and the box (ds_ldp.c,
 * DAQP's least-distance core on a static workspace), shared by the QP and the sequential
 * projection solvers. */
#ifndef DS_LDP_H
#define DS_LDP_H

#include "ds_config.h"
#include "types.h" /* DAQP's workspace (vendored, see DAQP_LICENSE) */

#define DS_LDP_NC (DS_NU + DS_M) /* constraints: the box (simple bounds), one row per barrier */

struct ds_ldp_mem {
    double g[DS_M * DS_NU]; /* rows g_i (row-major); also DAQP's M */
    double e[DS_M];         /* constraint i: e_i + g_i^T u >= 0 */
    double uq[DS_NU];       /* DAQP's projection (before the polish) */
    /* DAQP's least-distance workspace, statically sized (as DAQP's own code generator
       sizes it for n = DS_NU, m = DS_LDP_NC, ms = DS_NU, no soft constraints) */
    double dupper[DS_LDP_NC], dlower[DS_LDP_NC];
    int sense[DS_LDP_NC];
    double x[DS_NU + 1], xold[DS_NU + 1];
    double lam[DS_NU + 1], lam_star[DS_NU + 1], u[DS_NU + 1];
    double L[(DS_NU + 1) * (DS_NU + 2) / 2], D[DS_NU + 1], xldl[DS_NU + 1], zldl[DS_NU + 1];
    int ws[DS_NU + 1];
    int prox_mask[DS_NU];
    double mu[DS_M];
    DAQPSettings settings;
    DAQPWorkspace work;
    /* polish */
    int active[DS_NU + 1], fixed[DS_NU], free_[DS_NU];
    double gram[(DS_NU + 1) * (DS_NU + 1)], rhs[DS_NU + 1], y[DS_NU + 1];
};

#endif
