/*
 * A control loop around the exported fast stage, as a microcontroller or a ros2_control
 * controller would run it: static memory, one release and one step per sampling instant.
 *
 * The plant is simulated with the exported model itself (ds_f, through a second capsule);
 * the "planner" proposes a constant input for the slot tau_s ahead at every instant (here:
 * drive straight at the obstacle), and the fast stage certifies what is released. Prints
 * per instant: k, the released input, whether it was certified, its source, h(x).
 *
 * Build with the exported sources:  cc -std=c99 -O2 -Wall -Werror -o loop loop.c *.c -lm
 * Run:                              ./loop STEPS PROPOSAL X0...
 */
#include <stdio.h>
#include <stdlib.h>

#include "ds_fast_stage.h"

static ds_capsule stage, plant; /* static: no malloc anywhere */

int main(int argc, char **argv) {
    double x[DS_NX], xn[DS_NX], u0[DS_NU], proposal[DS_NU], h = 0.0;
    double rel[DS_REL_SIZE], rec[DS_REC_SIZE];
    const double T = 0.05; /* the period the stage was built for, seconds */
    int steps, i, k, f, hmin_fn, uncertified = 0;
    if (argc != 3 + DS_NX) {
        fprintf(stderr, "usage: %s STEPS PROPOSAL X0 (%d numbers)\n", argv[0], DS_NX);
        return 2;
    }
    steps = atoi(argv[1]);
    for (i = 0; i < DS_NU; ++i) proposal[i] = u0[i] = atof(argv[2]);
    for (i = 0; i < DS_NX; ++i) x[i] = atof(argv[3 + i]);
    if (ds_init(&stage) != DS_OK || ds_init(&plant) != DS_OK) return 3;
    f = ds_function_index("ds_f");
    hmin_fn = ds_function_index("ds_h");
    /* Step 2: chained-permissive inputs for the first slots (the compiled backup policy,
     * else the constant u0, shielded along the model) */
    if (ds_fast_init(&stage, T, x, u0) != DS_OK || ds_fast_start(&stage, 0.0) != DS_OK) {
        fprintf(stderr, "x0 is not in the safe set, or Step 2 found no permissive input\n");
        return 4;
    }
    for (k = 0; k < steps; ++k) {
        const double now = k * T; /* a real loop reads its clock here */
        const double *arg[2];
        double *res[1];
        /* 1. release slot k and apply it now (never an input on arrival) */
        if (ds_fast_release(&stage, k, rel) != DS_OK) return 5;
        uncertified += rel[DS_REL_CERTIFIED] == 0.0;
        arg[0] = x;
        arg[1] = rel + DS_REL_U;
        res[0] = xn;
        if (ds_call(&plant, f, arg, res) != DS_OK) return 5;
        /* 2. a proposal for slot k + tau_s, then the fast stage at the measured x(k) */
        ds_fast_offer(&stage, k + DS_FAST_TAU, k, 1, proposal);
        if (ds_fast_step(&stage, k, x, now, 0.0, 0.0, rec) != DS_OK) return 6;
        arg[0] = x;
        res[0] = &h;
        ds_call(&plant, hmin_fn, arg, res);
        printf("%d %.6f %d %d %.6f\n", k, rel[DS_REL_U], (int)rel[DS_REL_CERTIFIED],
               (int)rel[DS_REL_SOURCE], h);
        for (i = 0; i < DS_NX; ++i) x[i] = xn[i];
    }
    printf("uncertified releases: %d\n", uncertified);
    ds_deinit(&plant);
    ds_deinit(&stage);
    return 0;
}
