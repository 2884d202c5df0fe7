/*
 * delayshield native runtime: predictor (eq. 18), nominal controller, shield (eqs. 20-21),
 * Step 2 (chained-permissive initial inputs).
 *
 * Compiled together with ds_model.c (CasADi-generated: ds_psi, ds_psi_min, optionally
 * ds_psi_block; with a step: ds_predict, ds_f, ds_h, ds_levels, optionally ds_nominal),
 * ds_config.h (dimensions, bounds, margin, tolerance, solver settings) and ds_signature.c.
 *
 * The scalar solver below gives the answer of delayshield/solvers/scalar.py with the same
 * building blocks (grid with the clipped u_H inserted, Brent's method as in SciPy's brentq,
 * golden-section refinement of negative local maxima, nudge to the permissive side); it
 * samples the grid outwards from u_H and stops early instead of sampling all of it.
 *
 * Not thread-safe: work memory is static. Serialise calls (the Python wrapper holds a lock
 * per loaded library).
 *
 * Status codes returned by ds_filter / ds_step / ds_reset:
 *   0  u_H permissive, passed through (ds_reset: every initial input certified)
 *   1  u_H replaced by the nearest permissive input (certified)
 *   2  u_H not permissive and no native solver for this problem (caller must solve)
 *   3  no permissive input found; out holds the input with the largest psi found
 *   4  the nominal input is not finite
 *   5  the state (measured or predicted) is not finite
 *   6  ds_reset: the initial state is not in C_hat
 * Certified (0 or 1) means min_i psi_r^i >= DS_MARGIN (pass-through) or >= DS_MARGIN - DS_TOL
 * (a refined root), NaN never certifying, and the input inside the bounds.
 *
 * Layouts (doubles):
 *   ds_filter out  = [u (NU), psi_r^i (M), min_i psi_r^i (1)]
 *   ds_step   out  = [u (NU), u_H (NU), x_hat (NX), psi_r^i (M), min_i psi_r^i (1)]
 *   buf            = NU x TAU, column-major, oldest input first
 */
#include <math.h>
#include <string.h>

#include "ds_config.h"
#include "ds_model.h"

#define DS_MAX(a, b) ((a) > (b) ? (a) : (b))

static casadi_int ds_iw[DS_SZ_IW > 0 ? DS_SZ_IW : 1];
static casadi_real ds_w[DS_SZ_W > 0 ? DS_SZ_W : 1];
static const casadi_real *ds_arg[DS_SZ_ARG > 0 ? DS_SZ_ARG : 1];
static casadi_real *ds_res[DS_SZ_RES > 0 ? DS_SZ_RES : 1];

static void ds_psi_all(const double *x, const double *u, double *out) {
    ds_arg[0] = x;
    ds_arg[1] = u;
    ds_res[0] = out;
    ds_psi(ds_arg, ds_res, ds_iw, ds_w, 0);
}

static double ds_g(const double *x, double u) {
    double out, uu = u;
    ds_arg[0] = x;
    ds_arg[1] = &uu;
    ds_res[0] = &out;
    ds_psi_min(ds_arg, ds_res, ds_iw, ds_w, 0);
    out -= DS_MARGIN;
    return isnan(out) ? -INFINITY : out;
}

static int ds_within_bounds(const double *u) {
    for (int i = 0; i < DS_NU; ++i) {
        if (!(u[i] >= DS_LB[i]) || !(u[i] <= DS_UB[i])) return 0;
    }
    return 1;
}

/* Minimum that propagates NaN (a NaN psi never certifies an input). */
static double ds_min(const double *v, int n) {
    double m = v[0];
    for (int i = 0; i < n; ++i) {
        if (isnan(v[i])) return NAN;
        m = v[i] < m ? v[i] : m;
    }
    return m;
}

#if DS_SCALAR_SOLVER
#define DS_ROOT_XTOL 1e-15
#define DS_ROOT_RTOL (4 * 2.220446049250313e-16)
#define DS_INV_PHI 0.6180339887498949

static double ds_brent_root(const double *x, double xa, double xb, double fa, double fb) {
    double xpre = xa, xcur = xb, fpre = fa, fcur = fb;
    double xblk = 0.0, fblk = 0.0, spre = 0.0, scur = 0.0, sbis, delta, stry, dpre, dblk;
    if (fpre == 0.0) return xpre;
    if (fcur == 0.0) return xcur;
    for (int i = 0; i < 200; ++i) {
        if (fpre != 0.0 && fcur != 0.0 && ((fpre < 0.0) != (fcur < 0.0))) {
            xblk = xpre;
            fblk = fpre;
            spre = scur = xcur - xpre;
        }
        if (fabs(fblk) < fabs(fcur)) {
            xpre = xcur; xcur = xblk; xblk = xpre;
            fpre = fcur; fcur = fblk; fblk = fpre;
        }
        delta = (DS_ROOT_XTOL + DS_ROOT_RTOL * fabs(xcur)) / 2.0;
        sbis = (xblk - xcur) / 2.0;
        if (fcur == 0.0 || fabs(sbis) < delta) return xcur;
        if (fabs(spre) > delta && fabs(fcur) < fabs(fpre)) {
            if (xpre == xblk) {
                stry = -fcur * (xcur - xpre) / (fcur - fpre);
            } else {
                dpre = (fpre - fcur) / (xpre - xcur);
                dblk = (fblk - fcur) / (xblk - xcur);
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre));
            }
            double lim = 3.0 * fabs(sbis) - delta;
            if (2.0 * fabs(stry) < (fabs(spre) < lim ? fabs(spre) : lim)) {
                spre = scur;
                scur = stry;
            } else {
                spre = sbis;
                scur = sbis;
            }
        } else {
            spre = sbis;
            scur = sbis;
        }
        xpre = xcur;
        fpre = fcur;
        xcur += fabs(scur) > delta ? scur : (sbis > 0.0 ? delta : -delta);
        fcur = ds_g(x, xcur);
    }
    return xcur;
}

static double ds_golden_max(const double *x, double a, double b, double *g_out) {
    double c = b - DS_INV_PHI * (b - a), d = a + DS_INV_PHI * (b - a);
    double gc = ds_g(x, c), gd = ds_g(x, d);
    for (int i = 0; i < 200; ++i) {
        if (b - a <= 1e-12 * DS_MAX(1.0, fabs(a) + fabs(b))) break;
        if (gc > gd) {
            b = d; d = c; gd = gc;
            c = b - DS_INV_PHI * (b - a);
            gc = ds_g(x, c);
        } else {
            a = c; c = d; gc = gd;
            d = a + DS_INV_PHI * (b - a);
            gd = ds_g(x, d);
        }
    }
    if (gc > gd) { *g_out = gc; return c; }
    *g_out = gd;
    return d;
}

static double ds_ulp(double v) {
    double a = fabs(v);
    return nextafter(a, INFINITY) - a;
}

static double ds_to_permissive(const double *x, double root, double safe_end) {
    if (ds_g(x, root) >= 0.0) return root;
    double direction = safe_end > root ? 1.0 : -1.0;
    double step = ds_ulp(root);
    for (int i = 0; i < 64; ++i) {
        double cand = root + direction * step;
        if ((cand - safe_end) * direction >= 0.0) break;
        if (ds_g(x, cand) >= 0.0) return cand;
        step *= 2.0;
    }
    return safe_end;
}

static double ds_root(const double *x, double a, double b, double ga, double gb) {
    double safe_end = ga >= 0.0 ? a : b;
    if (ga == 0.0 || gb == 0.0) return ga == 0.0 ? a : b;
    if (!(isfinite(ga) && isfinite(gb))) return safe_end;
    return ds_to_permissive(x, ds_brent_root(x, a, b, ga, gb), safe_end);
}

static double ds_distance(double p, double a, double b) {
    double lo = a <= b ? a : b, hi = a <= b ? b : a;
    if (p < lo) return lo - p;
    if (p > hi) return p - hi;
    return 0.0;
}

static double ds_grid[DS_GRID];
static double ds_vals[DS_GRID];
static char ds_known[DS_GRID];
static char ds_is_peak[DS_GRID];
static double ds_peak_u[DS_GRID];
static double ds_peak_g[DS_GRID];

/* Search state shared by the helpers below. */
static int ds_have;
static double ds_found, ds_best_dist, ds_uh;

/* Is u a better answer: nearer u_H, or as near and smaller (the Python solver's rule). */
static int ds_better(double u) {
    double d = fabs(u - ds_uh);
    return !ds_have || d < ds_best_dist || (d == ds_best_dist && u < ds_found);
}

static void ds_offer(const double *x, double r) {
    if (ds_g(x, r) >= 0.0 && ds_better(r)) {
        ds_found = r;
        ds_best_dist = fabs(r - ds_uh);
        ds_have = 1;
    }
}

static void ds_cell_root(const double *x, double a, double b, double ga, double gb) {
    if ((ga >= 0.0) == (gb >= 0.0)) return;
    if (ds_have && ds_distance(ds_uh, a, b) >= ds_best_dist) return;
    ds_offer(x, ds_root(x, a, b, ga, gb));
}

/* Refine a sampled negative local maximum at i (neighbours known) and search its cells. */
static void ds_peak(const double *x, int i) {
    double v = ds_vals[i];
    if (!(isfinite(v) && v < 0.0 && v >= ds_vals[i - 1] && v >= ds_vals[i + 1])) return;
    double a = ds_grid[i - 1], b = ds_grid[i + 1], gp;
    /* with an answer in hand, a window here could not be closer: skip the refinement */
    if (ds_have && ds_distance(ds_uh, a, b) >= ds_best_dist) return;
    double peak = ds_golden_max(x, a, b, &gp);
    ds_is_peak[i] = 1;
    ds_peak_u[i] = peak;
    ds_peak_g[i] = gp;
    if (gp >= 0.0) {
        ds_cell_root(x, a, peak, ds_vals[i - 1], gp);
        ds_cell_root(x, peak, b, gp, ds_vals[i + 1]);
    }
}

#if DS_BLOCK > 1
/* Sample ds_grid[i0..i0+DS_BLOCK-1] (clipped to the grid) in one call of the generated
 * block function: the terms that depend on x only are computed once for the block. The
 * values are bit for bit those of ds_g (same operations, shared). */
static void ds_fill(const double *x, int i0) {
    double us[DS_BLOCK], gs[DS_BLOCK];
    int n = DS_GRID;
    if (i0 < 0) i0 = 0;
    if (i0 > n - DS_BLOCK) i0 = n - DS_BLOCK;
    for (int j = 0; j < DS_BLOCK; ++j) us[j] = ds_grid[i0 + j];
    ds_arg[0] = x;
    ds_arg[1] = us;
    ds_res[0] = gs;
    ds_psi_block(ds_arg, ds_res, ds_iw, ds_w, 0);
    for (int j = 0; j < DS_BLOCK; ++j) {
        if (!ds_known[i0 + j]) {
            double v = gs[j] - DS_MARGIN;
            ds_vals[i0 + j] = isnan(v) ? -INFINITY : v;
            ds_known[i0 + j] = 2; /* sampled, not yet visited */
        }
    }
}
#endif

static void ds_point(const double *x, int i, int direction) {
#if DS_BLOCK > 1
    if (!ds_known[i]) ds_fill(x, direction > 0 ? i : i - DS_BLOCK + 1);
#else
    (void)direction;
    ds_vals[i] = ds_g(x, ds_grid[i]);
#endif
    ds_known[i] = 1;
    if (ds_vals[i] >= 0.0 && ds_better(ds_grid[i])) {
        ds_found = ds_grid[i];
        ds_best_dist = fabs(ds_grid[i] - ds_uh);
        ds_have = 1;
    }
}

/* Nearest u to uh with g >= 0; returns 1 if found (u written), else 0 (u = best found).
 *
 * Same answer as the Python solver, which samples the whole grid at once: here the grid is
 * sampled outwards from the clipped u_H and the search stops on each side once no cell
 * further out can hold a point closer than the best one found, so a typical active step
 * evaluates a handful of grid points instead of all of them. */
static int ds_scalar_solve(const double *x, double uh, double *u) {
    const int n = DS_GRID;
    double lo = isfinite(DS_LB[0]) ? DS_LB[0] : uh - DS_RADIUS;
    double hi = isfinite(DS_UB[0]) ? DS_UB[0] : uh + DS_RADIUS;
    if (!isfinite(DS_LB[0]) && isfinite(DS_UB[0])) lo = fmin(lo, DS_UB[0] - 2 * DS_RADIUS);
    if (isfinite(DS_LB[0]) && !isfinite(DS_UB[0])) hi = fmax(hi, DS_LB[0] + 2 * DS_RADIUS);
    double uclip = uh < lo ? lo : (uh > hi ? hi : uh);
    double step = (hi - lo) / (n - 2);
    int k = 0, j = 0, c = 0;
    for (int i = 0; i < n - 1; ++i) {
        double v = i == n - 2 ? hi : (double)i * step + lo;
        if (!k && v > uclip) { c = j; ds_grid[j++] = uclip; k = 1; }
        ds_grid[j++] = v;
    }
    if (!k) { c = j; ds_grid[j++] = uclip; }
    memset(ds_known, 0, sizeof(ds_known));
    memset(ds_is_peak, 0, sizeof(ds_is_peak));
    ds_have = 0;
    ds_found = 0.0;
    ds_best_dist = INFINITY;
    ds_uh = uh;

    int l = c, r = c;
    ds_point(x, c, 1);
    for (;;) {
        /* a side needs more samples while its second-outermost point is closer than the
           best answer (cells and refined maxima beyond it cannot be closer) */
        int inner_r = r > c ? r - 1 : r, inner_l = l < c ? l + 1 : l;
        int grow_r = r < n - 1 && (!ds_have || fabs(ds_grid[inner_r] - uh) < ds_best_dist);
        int grow_l = l > 0 && (!ds_have || fabs(ds_grid[inner_l] - uh) < ds_best_dist);
        if (!grow_r && !grow_l) break;
        int right = grow_r && (!grow_l || fabs(ds_grid[r + 1] - uh) <= fabs(ds_grid[l - 1] - uh));
        if (right) {
            ds_point(x, ++r, 1);
            ds_cell_root(x, ds_grid[r - 1], ds_grid[r], ds_vals[r - 1], ds_vals[r]);
            if (r - 1 > l) ds_peak(x, r - 1);
        } else {
            ds_point(x, --l, -1);
            ds_cell_root(x, ds_grid[l], ds_grid[l + 1], ds_vals[l], ds_vals[l + 1]);
            if (l + 1 < r) ds_peak(x, l + 1);
        }
    }
    if (ds_have) {
        *u = ds_found;
        return 1;
    }
    /* Not found: the whole grid is known; best effort in the Python solver's order. */
    double best_u = ds_grid[0], best_g = ds_vals[0];
    for (int i = 1; i < n; ++i) {
        if (ds_vals[i] > best_g) { best_g = ds_vals[i]; best_u = ds_grid[i]; }
    }
    for (int i = 1; i + 1 < n; ++i) {
        if (ds_is_peak[i] && ds_peak_g[i] > best_g) { best_g = ds_peak_g[i]; best_u = ds_peak_u[i]; }
    }
    *u = best_u;
    return 0;
}
#endif

static int ds_all_finite(const double *v, int n) {
    for (int i = 0; i < n; ++i) {
        if (!isfinite(v[i])) return 0;
    }
    return 1;
}

/* Shield at state s (DS_NS) for candidate uh. out = [u (NU), psi_r^i (M), min psi (1)]. */
int ds_filter(const double *s, const double *uh, double *out) {
    double *u = out, *psi = out + DS_NU, *pmin = out + DS_NU + DS_M;
    if (!ds_all_finite(s, DS_NS)) return 5;
    if (!ds_all_finite(uh, DS_NU)) return 4;
    ds_psi_all(s, uh, psi);
    *pmin = ds_min(psi, DS_M);
    if (*pmin >= DS_MARGIN && ds_within_bounds(uh)) {
        memcpy(u, uh, sizeof(double) * DS_NU);
        return 0;
    }
#if DS_SCALAR_SOLVER
    int have = ds_scalar_solve(s, uh[0], u);
    ds_psi_all(s, u, psi);
    *pmin = ds_min(psi, DS_M);
    if (have && *pmin >= DS_MARGIN - DS_TOL && ds_within_bounds(u)) return 1;
    return 3;
#else
    memcpy(u, uh, sizeof(double) * DS_NU);
    return 2;
#endif
}

#if DS_HAS_STEP
/* x_hat (eq. 18) from the measured x and the buffer (NU x TAU, column-major, oldest first). */
void ds_predict_state(const double *x, const double *buf, double *xhat) {
    ds_arg[0] = x;
    ds_arg[1] = buf;
    ds_res[0] = xhat;
    ds_predict(ds_arg, ds_res, ds_iw, ds_w, 0);
}

/* Shift u into the buffer (the oldest input leaves). */
void ds_push(double *buf, const double *u) {
#if DS_TAU > 0
    memmove(buf, buf + DS_NU, sizeof(double) * DS_NU * (DS_TAU - 1));
    memcpy(buf + DS_NU * (DS_TAU - 1), u, sizeof(double) * DS_NU);
#else
    (void)buf;
    (void)u;
#endif
}

static void ds_model_step(const double *x, const double *u, double *xn) {
    ds_arg[0] = x;
    ds_arg[1] = u;
    ds_res[0] = xn;
    ds_f(ds_arg, ds_res, ds_iw, ds_w, 0);
}

static double ds_levels_min(const double *x) {
    double out;
    ds_arg[0] = x;
    ds_res[0] = &out;
    ds_levels(ds_arg, ds_res, ds_iw, ds_w, 0);
    return out;
}

#define DS_BUF (DS_NU * (DS_TAU > 0 ? DS_TAU : 1))
#define DS_OUT (2 * DS_NU + DS_NX + DS_M + 1)
#define DS_FOUT (DS_NU + DS_M + 1)

#if DS_HAS_NOMINAL
static int ds_nominal_at(const double *xhat, double *uh) {
    ds_arg[0] = xhat;
    ds_res[0] = uh;
    ds_nominal(ds_arg, ds_res, ds_iw, ds_w, 0);
    return ds_all_finite(uh, DS_NU);
}

#endif

/* Step 3 alone: out's x_hat = prediction from x and buf. Status 0, or 5 if not finite. */
int ds_begin(const double *x, const double *buf, double *out) {
    double *xhat = out + 2 * DS_NU;
    if (!ds_all_finite(x, DS_NX)) return 5;
    ds_predict_state(x, buf, xhat);
    return ds_all_finite(xhat, DS_NX) ? 0 : 5;
}

/* Step 5 after a nominal input computed elsewhere: filter out's u_H (at out's x_hat, or at
 * [x, buf] for the augmented system), write u and psi, push u into buf when certified. */
int ds_finish(const double *x, double *buf, double *out) {
    double *uh = out + DS_NU, *xhat = out + 2 * DS_NU;
    double filt[DS_FOUT];
    if (!ds_all_finite(uh, DS_NU)) return 4;
#if DS_AUGMENTED
    double s[DS_NS];
    memcpy(s, x, sizeof(double) * DS_NX);
    memcpy(s + DS_NX, buf, sizeof(double) * DS_NU * DS_TAU);
    (void)xhat;
    int status = ds_filter(s, uh, filt);
#else
    (void)x;
    int status = ds_filter(xhat, uh, filt);
#endif
    memcpy(out, filt, sizeof(double) * DS_NU);
    memcpy(out + 2 * DS_NU + DS_NX, filt + DS_NU, sizeof(double) * (DS_M + 1));
    if (status <= 1) ds_push(buf, out);
    return status;
}

#if DS_HAS_NOMINAL
/* One controller step (Steps 3-5). out = [u, u_H, x_hat, psi_r^i, min psi] (see above).
 * The buffer is updated in place when the step is certified (status 0 or 1). */
int ds_step(const double *x, double *buf, double *out) {
    int status = ds_begin(x, buf, out);
    if (status) return status;
    if (!ds_nominal_at(out + 2 * DS_NU, out + DS_NU)) return 4;
    return ds_finish(x, buf, out);
}

/* ds_step for n rollouts (X: n x NX, BUF: n x DS_BUF, OUT: n x DS_OUT, row-major); rollouts
 * with alive[k] == 0 are skipped. status[k] receives ds_step's status. */
void ds_step_batch(int n, const double *X, double *BUF, double *OUT, int *status,
                   const int *alive) {
    for (int k = 0; k < n; ++k) {
        if (alive[k]) status[k] = ds_step(X + k * DS_NX, BUF + k * DS_BUF, OUT + k * DS_OUT);
    }
}

#if !DS_AUGMENTED
/* Step 2: inputs (NU x CHAIN, column-major) u(-CHAIN..-1), each the shielded nominal input at
 * the state the model reaches from x0 after the earlier ones, so that [x0, inputs] lies in
 * C_hat_tau (eq. 15). Status 0 when all are certified; 6 when x0 is not in C_hat; 3, 4 or 5
 * as ds_filter/ds_step (inputs then holds the chain up to the failing input). */
int ds_reset(const double *x0, double *inputs) {
    double x[DS_NX], xn[DS_NX], uh[DS_NU], filt[DS_FOUT];
    if (!ds_all_finite(x0, DS_NX)) return 5;
    if (!(ds_levels_min(x0) >= 0.0)) return 6;
    memcpy(x, x0, sizeof(double) * DS_NX);
    for (int k = 0; k < DS_CHAIN; ++k) {
        if (!ds_nominal_at(x, uh)) return 4;
        int status = ds_filter(x, uh, filt);
        memcpy(inputs + k * DS_NU, filt, sizeof(double) * DS_NU);
        if (status > 1) return status == 2 ? 2 : (status == 5 ? 5 : 3);
        ds_model_step(x, filt, xn);
        memcpy(x, xn, sizeof(double) * DS_NX);
    }
    return 0;
}

/* ds_reset for n initial states (X0: n x NX; INPUTS: n x NU*CHAIN). */
void ds_reset_batch(int n, const double *X0, double *INPUTS, int *status) {
    for (int k = 0; k < n; ++k) {
        status[k] = ds_reset(X0 + k * DS_NX, INPUTS + k * DS_NU * (DS_CHAIN > 0 ? DS_CHAIN : 1));
    }
}
#endif
#endif

/* The model's step and min_i h_i over n states (row-major), for vectorised rollouts. */
void ds_f_batch(int n, const double *X, const double *U, double *XN) {
    for (int k = 0; k < n; ++k) ds_model_step(X + k * DS_NX, U + k * DS_NU, XN + k * DS_NX);
}

void ds_h_batch(int n, const double *X, double *H) {
    for (int k = 0; k < n; ++k) {
        ds_arg[0] = X + k * DS_NX;
        ds_res[0] = H + k;
        ds_h(ds_arg, ds_res, ds_iw, ds_w, 0);
    }
}
#endif
