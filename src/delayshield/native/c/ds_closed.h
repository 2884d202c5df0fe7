/* delayshield native runtime: memory of the closed-form scalar solver (ds_closed.c). */
#ifndef DS_CLOSED_H
#define DS_CLOSED_H

#include "ds_config.h"

#define DS_MAX_INTERVALS 64

struct ds_closed_mem {
    double coef[DS_NCOEF];                 /* the barriers' coefficients at x */
    double pieces[2 * DS_MAX_INTERVALS][2]; /* the permissive set so far (sorted, disjoint) */
    double own[DS_MAX_INTERVALS + 2][2];    /* one barrier's permissive set */
    double next[2 * DS_MAX_INTERVALS][2];   /* an intersection being built */
    char skip[2 * DS_MAX_INTERVALS];        /* pieces whose nudge failed */
};

#endif
