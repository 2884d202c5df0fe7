/*
 * delayshield native runtime, solver part: the exact scalar grid search (one input).
 *
 * It gives the answer of delayshield/solvers/scalar.py with the same building blocks (grid
 * with the clipped u_H inserted, Brent's method as in SciPy's brentq, golden-section
 * refinement of negative local maxima, nudge to the permissive side); it samples the grid
 * outwards from u_H and stops early instead of sampling all of it. Its memory is
 * c->parts.scalar (ds_scalar.h).
 */
#include "ds_shield.h"

#if DS_SOLVER == DS_SOLVER_SCALAR_GRID || DS_SOLVER == DS_SOLVER_CLOSED_FORM

#define DS_ROOT_XTOL 1e-15
#define DS_ROOT_RTOL (4 * 2.220446049250313e-16)
#define DS_INV_PHI 0.6180339887498949

static double ds_brent_root(ds_capsule *c, const double *x, double xa, double xb, double fa,
                            double fb) {
    double xpre = xa, xcur = xb, fpre = fa, fcur = fb;
    double xblk = 0.0, fblk = 0.0, spre = 0.0, scur = 0.0, sbis, delta, stry, dpre, dblk;
    int i;
    if (fpre == 0.0) return xpre;
    if (fcur == 0.0) return xcur;
    for (i = 0; i < 200; ++i) {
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
            double lim;
            if (xpre == xblk) {
                stry = -fcur * (xcur - xpre) / (fcur - fpre);
            } else {
                dpre = (fpre - fcur) / (xpre - xcur);
                dblk = (fblk - fcur) / (xblk - xcur);
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre));
            }
            lim = 3.0 * fabs(sbis) - delta;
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
        fcur = ds_g(c, x, xcur);
    }
    return xcur;
}

/* golden_max of delayshield/solvers/scalar.py: a maximum of fn(c, x, u, arg) on [a, b];
 * returns u, its value in *g_out (shared with ds_priority.c). */
double ds_golden(ds_capsule *c, const double *x, double a, double b, ds_objective fn, int arg,
                 double *g_out) {
    double cc = b - DS_INV_PHI * (b - a), d = a + DS_INV_PHI * (b - a);
    double gc = fn(c, x, cc, arg), gd = fn(c, x, d, arg);
    int i;
    for (i = 0; i < 200; ++i) {
        if (b - a <= 1e-12 * DS_MAX(1.0, fabs(a) + fabs(b))) break;
        if (gc > gd) {
            b = d; d = cc; gd = gc;
            cc = b - DS_INV_PHI * (b - a);
            gc = fn(c, x, cc, arg);
        } else {
            a = cc; cc = d; gc = gd;
            d = a + DS_INV_PHI * (b - a);
            gd = fn(c, x, d, arg);
        }
    }
    if (gc > gd) { *g_out = gc; return cc; }
    *g_out = gd;
    return d;
}

static double ds_g_objective(ds_capsule *c, const double *x, double u, int arg) {
    (void)arg;
    return ds_g(c, x, u);
}

static double ds_ulp(double v) {
    double a = fabs(v);
    return nextafter(a, INFINITY) - a;
}

static double ds_to_permissive(ds_capsule *c, const double *x, double root, double safe_end) {
    double direction, step;
    int i;
    if (ds_g(c, x, root) >= 0.0) return root;
    direction = safe_end > root ? 1.0 : -1.0;
    step = ds_ulp(root);
    for (i = 0; i < 64; ++i) {
        double cand = root + direction * step;
        if ((cand - safe_end) * direction >= 0.0) break;
        if (ds_g(c, x, cand) >= 0.0) return cand;
        step *= 2.0;
    }
    return safe_end;
}

static double ds_root(ds_capsule *c, const double *x, double a, double b, double ga,
                      double gb) {
    double safe_end = ga >= 0.0 ? a : b;
    if (ga == 0.0 || gb == 0.0) return ga == 0.0 ? a : b;
    if (!(isfinite(ga) && isfinite(gb))) return safe_end;
    return ds_to_permissive(c, x, ds_brent_root(c, x, a, b, ga, gb), safe_end);
}

/* The uniform point i (0 <= i <= DS_GRID - 2) and point i of the grid with the clipped u_H
 * inserted: the values the Python solver's scalar_grid array holds, bit for bit. */
static inline double ds_base_at(const struct ds_scalar_mem *m, int i) {
    return i == DS_GRID - 2 ? m->hi : (double)i * m->step + m->lo;
}

static inline double ds_grid_at(const struct ds_scalar_mem *m, int i) {
    if (i < m->cidx) return ds_base_at(m, i);
    if (i == m->cidx) return m->uclip;
    return ds_base_at(m, i - 1);
}

static double ds_distance(double p, double a, double b) {
    double lo = a <= b ? a : b, hi = a <= b ? b : a;
    if (p < lo) return lo - p;
    if (p > hi) return p - hi;
    return 0.0;
}

/* Is u a better answer: nearer u_H, or as near and smaller (the Python solver's rule). */
static int ds_better(const struct ds_scalar_mem *m, double u) {
    double d = fabs(u - m->uh);
    return !m->have || d < m->best_dist || (d == m->best_dist && u < m->found);
}

static void ds_offer(ds_capsule *c, const double *x, double r) {
    struct ds_scalar_mem *m = &c->parts.scalar;
    if (ds_g(c, x, r) >= 0.0 && ds_better(m, r)) {
        m->found = r;
        m->best_dist = fabs(r - m->uh);
        m->have = 1;
    }
}

static void ds_cell_root(ds_capsule *c, const double *x, double a, double b, double ga,
                         double gb) {
    const struct ds_scalar_mem *m = &c->parts.scalar;
    if ((ga >= 0.0) == (gb >= 0.0)) return;
    if (m->have && ds_distance(m->uh, a, b) >= m->best_dist) return;
    ds_offer(c, x, ds_root(c, x, a, b, ga, gb));
}

/* Refine a sampled negative local maximum at i (neighbours known) and search its cells. */
static void ds_peak(ds_capsule *c, const double *x, int i) {
    struct ds_scalar_mem *m = &c->parts.scalar;
    double v = m->vals[i], a, b, gp, peak;
    if (!(isfinite(v) && v < 0.0 && v >= m->vals[i - 1] && v >= m->vals[i + 1])) return;
    a = m->pts[i - 1];
    b = m->pts[i + 1];
    /* with an answer in hand, a window here could not be closer: skip the refinement */
    if (m->have && ds_distance(m->uh, a, b) >= m->best_dist) return;
    peak = ds_golden(c, x, a, b, ds_g_objective, 0, &gp);
    m->is_peak[i] = 1;
    m->peak_u[i] = peak;
    m->peak_g[i] = gp;
    if (gp >= 0.0) {
        ds_cell_root(c, x, a, peak, m->vals[i - 1], gp);
        ds_cell_root(c, x, peak, b, gp, m->vals[i + 1]);
    }
}

#if DS_BLOCK > 1
/* Sample grid[i0..i0+DS_BLOCK-1] (clipped to the grid) in one call of the generated block
 * function: the terms that depend on x only are computed once for the block. The values are
 * bit for bit those of ds_g (same operations, shared). */
static void ds_fill(ds_capsule *c, const double *x, int i0) {
    struct ds_scalar_mem *m = &c->parts.scalar;
    double us[DS_BLOCK], gs[DS_BLOCK];
    int n = DS_GRID, j;
    if (i0 < 0) i0 = 0;
    if (i0 > n - DS_BLOCK) i0 = n - DS_BLOCK;
    for (j = 0; j < DS_BLOCK; ++j) {
        us[j] = ds_grid_at(m, i0 + j);
        m->pts[i0 + j] = us[j];
        gs[j] = NAN;
    }
    DS_EVAL2(c, ds_psi_block, x, us, gs);
    for (j = 0; j < DS_BLOCK; ++j) {
        if (!m->known[i0 + j]) {
            double v = gs[j] - DS_MARGIN;
            m->vals[i0 + j] = isnan(v) ? -INFINITY : v;
            m->known[i0 + j] = 2; /* sampled, not yet visited */
        }
    }
}
#endif

static void ds_point(ds_capsule *c, const double *x, int i, int direction) {
    struct ds_scalar_mem *m = &c->parts.scalar;
#if DS_BLOCK > 1
    if (!m->known[i]) ds_fill(c, x, direction > 0 ? i : i - DS_BLOCK + 1);
#else
    (void)direction;
    m->pts[i] = ds_grid_at(m, i);
    m->vals[i] = ds_g(c, x, m->pts[i]);
#endif
    m->known[i] = 1;
    if (m->vals[i] >= 0.0) {
        double gi = m->pts[i];
        if (ds_better(m, gi)) {
            m->found = gi;
            m->best_dist = fabs(gi - m->uh);
            m->have = 1;
        }
    }
}

/* Nearest u to uh with g >= 0: DS_MODIFIED if found (u written), else DS_INFEASIBLE (u =
 * best found).
 *
 * Same answer as the Python solver, which samples the whole grid at once: here the grid is
 * sampled outwards from the clipped u_H and the search stops on each side once no cell
 * further out can hold a point closer than the best one found, so a typical active step
 * evaluates a handful of grid points instead of all of them. */
int ds_grid_solve(ds_capsule *c, const double *x, const double *uhp, double *u) {
    struct ds_scalar_mem *m = &c->parts.scalar;
    const int n = DS_GRID;
    const double uh = uhp[0];
    double lo = isfinite(ds_lb[0]) ? ds_lb[0] : uh - DS_RADIUS;
    double hi = isfinite(ds_ub[0]) ? ds_ub[0] : uh + DS_RADIUS;
    double uclip, best_u, best_g, est;
    int cidx = 0, i, l, r, j;
    if (!isfinite(ds_lb[0]) && isfinite(ds_ub[0])) lo = fmin(lo, ds_ub[0] - 2 * DS_RADIUS);
    if (isfinite(ds_lb[0]) && !isfinite(ds_ub[0])) hi = fmax(hi, ds_lb[0] + 2 * DS_RADIUS);
    uclip = uh < lo ? lo : (uh > hi ? hi : uh);
    m->lo = lo;
    m->hi = hi;
    m->step = (hi - lo) / (n - 2);
    m->uclip = uclip;
    /* cidx: the number of uniform points <= uclip (where the Python solver inserts it) */
    est = (uclip - lo) / m->step;
    j = est > (double)(n - 2) ? n - 2 : (est < 0.0 ? -1 : (int)est);
    while (j + 1 <= n - 2 && ds_base_at(m, j + 1) <= uclip) ++j;
    while (j >= 0 && ds_base_at(m, j) > uclip) --j;
    cidx = j + 1;
    m->cidx = cidx;
    memset(m->known, 0, sizeof(m->known));
    memset(m->is_peak, 0, sizeof(m->is_peak));
    m->have = 0;
    m->found = 0.0;
    m->best_dist = INFINITY;
    m->uh = uh;

    l = r = cidx;
    ds_point(c, x, cidx, 1);
    for (;;) {
        /* a side needs more samples while its second-outermost point is closer than the
           best answer (cells and refined maxima beyond it cannot be closer) */
        int inner_r = r > cidx ? r - 1 : r, inner_l = l < cidx ? l + 1 : l;
        int grow_r = r < n - 1 && (!m->have || fabs(m->pts[inner_r] - uh) < m->best_dist);
        int grow_l = l > 0 && (!m->have || fabs(m->pts[inner_l] - uh) < m->best_dist);
        int right;
        if (!grow_r && !grow_l) break;
        right = grow_r && (!grow_l || fabs(ds_grid_at(m, r + 1) - uh) <= fabs(ds_grid_at(m, l - 1) - uh));
        if (right) {
            ds_point(c, x, ++r, 1);
            if ((m->vals[r - 1] >= 0.0) != (m->vals[r] >= 0.0))
                ds_cell_root(c, x, m->pts[r - 1], m->pts[r], m->vals[r - 1], m->vals[r]);
            if (r - 1 > l && m->vals[r - 1] < 0.0) ds_peak(c, x, r - 1);
        } else {
            ds_point(c, x, --l, -1);
            if ((m->vals[l] >= 0.0) != (m->vals[l + 1] >= 0.0))
                ds_cell_root(c, x, m->pts[l], m->pts[l + 1], m->vals[l], m->vals[l + 1]);
            if (l + 1 < r && m->vals[l + 1] < 0.0) ds_peak(c, x, l + 1);
        }
    }
    if (m->have) {
        u[0] = m->found;
        return DS_MODIFIED;
    }
    /* Not found: the whole grid is known; best effort in the Python solver's order. */
    best_u = m->pts[0];
    best_g = m->vals[0];
    for (i = 1; i < n; ++i) {
        if (m->vals[i] > best_g) { best_g = m->vals[i]; best_u = m->pts[i]; }
    }
    for (i = 1; i + 1 < n; ++i) {
        if (m->is_peak[i] && m->peak_g[i] > best_g) {
            best_g = m->peak_g[i];
            best_u = m->peak_u[i];
        }
    }
    u[0] = best_u;
    return DS_INFEASIBLE;
}

#endif

#if DS_SOLVER == DS_SOLVER_SCALAR_GRID
int ds_solve(ds_capsule *c, const double *x, const double *uh, double *u) {
#if DS_LEX1
    return ds_priority_finish(c, x, uh, u, ds_grid_solve(c, x, uh, u));
#else
    return ds_grid_solve(c, x, uh, u);
#endif
}
#endif
