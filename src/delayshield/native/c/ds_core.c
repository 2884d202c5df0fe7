/*
 * delayshield native runtime, core: the capsule's life cycle, checked calls of the generated
 * functions and the certification helpers (see ds_core.h for the layout of the runtime).
 */
#ifndef DS_NO_MALLOC
#include <stdlib.h>
#endif

#include "ds_shield.h"

const double ds_lb[DS_NU] = DS_LB_VALUES;
const double ds_ub[DS_NU] = DS_UB_VALUES;

size_t ds_capsule_size(void) { return sizeof(ds_capsule); }

int ds_valid(const ds_capsule *c) {
    return c != NULL && c->magic == DS_CAPSULE_MAGIC && c->self == c;
}

/* Take a reference to every generated function and check out one memory slot of each; on
 * a refused slot give back what was taken and report DS_NO_SLOT. On a capsule that is
 * already initialised it does nothing and answers DS_OK (it keeps its slots and memory:
 * calling it twice takes no second slot); ds_deinit first to start afresh. */
int ds_init(ds_capsule *c) {
    int k;
    if (c == NULL) return DS_BAD_ARGUMENT;
    if (ds_valid(c)) return DS_OK;
    memset(c, 0, sizeof *c);
    for (k = 0; k < DS_N_FUNCTIONS; ++k) {
        const ds_function_entry *f = &ds_functions[k];
        f->incref();
        c->mem[k] = f->checkout();
        if (c->mem[k] < 0) {
            f->decref();
            while (k-- > 0) {
                ds_functions[k].release(c->mem[k]);
                ds_functions[k].decref();
            }
            memset(c, 0, sizeof *c);
            return DS_NO_SLOT;
        }
    }
    c->self = c;
    c->magic = DS_CAPSULE_MAGIC;
    return DS_OK;
}

/* Give the slots and references back; the capsule is then uninitialised (a second call, or
 * one on memory that was never initialised, does nothing). */
void ds_deinit(ds_capsule *c) {
    int k;
    if (!ds_valid(c)) return;
    c->magic = 0;
    c->self = NULL;
    for (k = DS_N_FUNCTIONS; k-- > 0;) {
        ds_functions[k].release(c->mem[k]);
        ds_functions[k].decref();
    }
}

#ifndef DS_NO_MALLOC
int ds_create(ds_capsule **out) {
    ds_capsule *c;
    int status;
    if (out == NULL) return DS_BAD_ARGUMENT;
    *out = NULL;
    c = (ds_capsule *)malloc(sizeof *c);
    if (c == NULL) return DS_NO_MEMORY;
    c->magic = 0; /* fresh memory is no capsule yet (ds_init reads the magic) */
    status = ds_init(c);
    if (status != DS_OK) {
        free(c);
        return status;
    }
    *out = c;
    return DS_OK;
}

void ds_free(ds_capsule *c) {
    if (c == NULL) return;
    ds_deinit(c);
    free(c);
}
#endif

int ds_function_count(void) { return DS_N_FUNCTIONS; }

int ds_function_index(const char *name) {
    int k;
    if (name == NULL) return -1;
    for (k = 0; k < DS_N_FUNCTIONS; ++k) {
        if (strcmp(ds_functions[k].name, name) == 0) return k;
    }
    return -1;
}

int ds_function_arity(int index, int *n_in, int *n_out) {
    if (index < 0 || index >= DS_N_FUNCTIONS || n_in == NULL || n_out == NULL)
        return DS_BAD_ARGUMENT;
    *n_in = ds_functions[index].n_in;
    *n_out = ds_functions[index].n_out;
    return DS_OK;
}

int ds_call(ds_capsule *c, int index, const double *const *arg, double *const *res) {
    const ds_function_entry *f;
    int i;
    if (!ds_valid(c) || index < 0 || index >= DS_N_FUNCTIONS || arg == NULL || res == NULL)
        return DS_BAD_ARGUMENT;
    f = &ds_functions[index];
    for (i = 0; i < f->n_in; ++i) c->arg[i] = arg[i];
    for (i = 0; i < f->n_out; ++i) c->res[i] = res[i];
    return f->eval(c->arg, c->res, c->iw, c->w, c->mem[index]) ? DS_EVAL_FAILED : DS_OK;
}

void ds_psi_all(ds_capsule *c, const double *s, const double *u, double *out) {
    DS_EVAL2(c, ds_psi, s, u, out);
}

double ds_g(ds_capsule *c, const double *s, double u) {
    double out = NAN, uu = u;
    DS_EVAL2(c, ds_psi_min, s, &uu, &out);
    out -= DS_MARGIN;
    return isnan(out) ? -INFINITY : out;
}

double ds_min(const double *v, int n) {
    double m = v[0];
    int i;
    for (i = 0; i < n; ++i) {
        if (isnan(v[i])) return NAN;
        m = v[i] < m ? v[i] : m;
    }
    return m;
}

int ds_within_bounds(const double *u) {
    int i;
    for (i = 0; i < DS_NU; ++i) {
        if (!(u[i] >= ds_lb[i]) || !(u[i] <= ds_ub[i])) return 0;
    }
    return 1;
}

int ds_all_finite(const double *v, int n) {
    int i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) return 0;
    }
    return 1;
}

int ds_certified(double psi_min, const double *u, int refined) {
    int enough = refined ? psi_min >= DS_MARGIN - DS_TOL : psi_min >= DS_MARGIN;
    return enough && ds_within_bounds(u);
}
