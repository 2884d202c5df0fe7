/* delayshield native runtime: memory of the exact QP projection (ds_qp.c). */
#ifndef DS_QP_H
#define DS_QP_H

#include "ds_config.h"

struct ds_qp_mem {
    double coef[DS_NCOEF]; /* [a_i, g_i] per barrier at x */
};

#endif
