/*
 * delayshield native runtime, solver part: closed-form permissive sets for one input.
 *
 * The twin of delayshield/solvers/exact.py (ClosedFormScalarSolver and the interval
 * helpers), operation for operation, so that both give the same bits: each barrier's
 * permissive set {u | psi_r^i(x, u) >= margin} is computed from its coefficient function
 * (affine a + g u, quadratic a + g u + q u^2, trig-affine A + B cos(c u) + C sin(c u)) as
 * sorted disjoint intervals of the searched range, the sets are intersected, and the point
 * nearest to u_H (ties: the smaller) is moved towards the middle of its interval (one
 * Newton step, then doubling steps) until the generated psi_r (not the closed form) is
 * >= margin. Refused (the exact grid search of
 * ds_scalar.c answers) when a coefficient is not finite, a set has more than
 * DS_MAX_INTERVALS pieces, the set is empty, or no candidate survives the nudge.
 * Its memory is c->parts.closed (ds_closed.h).
 */
#include "ds_shield.h"

#if DS_SOLVER == DS_SOLVER_CLOSED_FORM

#define DS_TWO_PI 6.283185307179586

int ds_grid_solve(ds_capsule *c, const double *x, const double *uh, double *u);

static const int ds_cf_kind[DS_M] = DS_CF_KIND_VALUES;
static const int ds_cf_offset[DS_M] = DS_CF_OFFSET_VALUES;
static const double ds_cf_freq[DS_M] = DS_CF_FREQ_VALUES;

/* Append [a, b] to out (n pieces), merging it with the last piece when they touch. */
static int ds_push_piece(double (*out)[2], int n, double a, double b) {
    if (n > 0 && a <= out[n - 1][1]) {
        if (b > out[n - 1][1]) out[n - 1][1] = b;
        return n;
    }
    out[n][0] = a;
    out[n][1] = b;
    return n + 1;
}

/* {u in [lo, hi] | e + g u >= 0} into out; returns the number of pieces. */
static int ds_affine_set(double e, double g, double lo, double hi, double (*out)[2]) {
    double t;
    if (g > 0.0) {
        t = -e / g;
        if (!(t <= hi)) return 0;
        out[0][0] = t > lo ? t : lo;
        out[0][1] = hi;
        return 1;
    }
    if (g < 0.0) {
        t = -e / g;
        if (!(t >= lo)) return 0;
        out[0][0] = lo;
        out[0][1] = t < hi ? t : hi;
        return 1;
    }
    if (e >= 0.0) {
        out[0][0] = lo;
        out[0][1] = hi;
        return 1;
    }
    return 0;
}

/* {u in [lo, hi] | e + g u + q u^2 >= 0} (roots by the stable formula). */
static int ds_quadratic_set(double e, double g, double q, double lo, double hi,
                            double (*out)[2]) {
    double disc, t, r1, r2, a, b;
    int n = 0;
    if (q == 0.0) return ds_affine_set(e, g, lo, hi, out);
    disc = g * g - 4.0 * q * e;
    if (q > 0.0 && disc <= 0.0) {
        out[0][0] = lo;
        out[0][1] = hi;
        return 1;
    }
    if (q < 0.0 && disc < 0.0) return 0;
    t = -0.5 * (g + copysign(sqrt(disc), g));
    r1 = t / q;
    r2 = t != 0.0 ? e / t : r1;
    if (r2 < r1) {
        a = r1;
        r1 = r2;
        r2 = a;
    }
    if (q < 0.0) {
        a = r1 > lo ? r1 : lo;
        b = r2 < hi ? r2 : hi;
        if (!(a <= b)) return 0;
        out[0][0] = a;
        out[0][1] = b;
        return 1;
    }
    if (r1 >= lo) n = ds_push_piece(out, n, lo, r1 < hi ? r1 : hi);
    if (r2 <= hi) n = ds_push_piece(out, n, r2 > lo ? r2 : lo, hi);
    return n;
}

/* {u in [lo, hi] | e + b cos(f u) + c sin(f u) >= 0}; -1 if more than DS_MAX_INTERVALS
 * pieces. */
static int ds_trig_set(double e, double b, double cc, double f, double lo, double hi,
                       double (*out)[2]) {
    double r = sqrt(b * b + cc * cc), k, w, phi, n_lo, n_hi, nn;
    int n = 0;
    if (r == 0.0) {
        if (!(e >= 0.0)) return 0;
        out[0][0] = lo;
        out[0][1] = hi;
        return 1;
    }
    k = -e / r;
    if (k > 1.0) return 0;
    if (k <= -1.0) {
        out[0][0] = lo;
        out[0][1] = hi;
        return 1;
    }
    w = acos(k);
    phi = atan2(cc, b);
    n_lo = floor((f * lo - phi - w) / DS_TWO_PI);
    n_hi = ceil((f * hi - phi + w) / DS_TWO_PI);
    /* refuse (the grid search answers) unless every period index is an exact integer:
     * beyond 2^52, or with infinite bounds, nn += 1 would not move */
    if (!(fabs(n_lo) < 4503599627370496.0 && fabs(n_hi) < 4503599627370496.0)) return -1;
    if (n_hi - n_lo + 1.0 > (double)DS_MAX_INTERVALS) return -1;
    for (nn = n_lo; nn <= n_hi; nn += 1.0) {
        double a = (phi - w + DS_TWO_PI * nn) / f;
        double z = (phi + w + DS_TWO_PI * nn) / f;
        if (a < lo) a = lo;
        if (z > hi) z = hi;
        if (a <= z) n = ds_push_piece(out, n, a, z);
    }
    return n;
}

/* Intersection of two sorted lists of disjoint closed intervals. */
static int ds_intersect(double (*s)[2], int ns, double (*t)[2], int nt, double (*out)[2]) {
    int i = 0, j = 0, n = 0;
    while (i < ns && j < nt) {
        double lo = s[i][0] > t[j][0] ? s[i][0] : t[j][0];
        double hi = s[i][1] < t[j][1] ? s[i][1] : t[j][1];
        if (lo <= hi) {
            out[n][0] = lo;
            out[n][1] = hi;
            ++n;
        }
        if (s[i][1] < t[j][1]) ++i;
        else ++j;
    }
    return n;
}

/* The permissive set within [lo, hi] into mem->pieces: its size, 0 if empty, -1 refused. */
static int ds_permissive_set(ds_capsule *c, const double *x, double lo, double hi) {
    struct ds_closed_mem *m = &c->parts.closed;
    int i, n = 1, no;
    DS_EVAL1(c, psi_coefficients, x, m->coef);
    if (c->failed) return -1;
    m->pieces[0][0] = lo;
    m->pieces[0][1] = hi;
    for (i = 0; i < DS_M; ++i) {
        const double *k = m->coef + ds_cf_offset[i];
        if (ds_cf_kind[i] == 0) {
            if (!(isfinite(k[0]) && isfinite(k[1]))) return -1;
            no = ds_affine_set(k[0] - DS_MARGIN, k[1], lo, hi, m->own);
        } else if (ds_cf_kind[i] == 1) {
            if (!(isfinite(k[0]) && isfinite(k[1]) && isfinite(k[2]))) return -1;
            no = ds_quadratic_set(k[0] - DS_MARGIN, k[1], k[2], lo, hi, m->own);
        } else {
            if (!(isfinite(k[0]) && isfinite(k[1]) && isfinite(k[2]))) return -1;
            no = ds_trig_set(k[0] - DS_MARGIN, k[1], k[2], ds_cf_freq[i], lo, hi, m->own);
            if (no < 0) return -1;
        }
        n = ds_intersect(m->pieces, n, m->own, no, m->next);
        if (n == 0) return 0;
        if (n > DS_MAX_INTERVALS) return -1;
        memcpy(m->pieces, m->next, sizeof(double) * 2 * (size_t)n);
    }
    return n;
}

/* d psi / d u at p of the barrier whose closed form is smallest there (ties: the first);
 * ClosedFormScalarSolver.slope_at. */
static double ds_cf_slope(const double *coef, double p) {
    double best = INFINITY, slope = NAN;
    int i;
    for (i = 0; i < DS_M; ++i) {
        const double *k = coef + ds_cf_offset[i];
        double v, sl;
        if (ds_cf_kind[i] == 0) {
            v = k[0] + k[1] * p;
            sl = k[1];
        } else if (ds_cf_kind[i] == 1) {
            v = (k[0] + k[1] * p) + (k[2] * p) * p;
            sl = k[1] + (2.0 * k[2]) * p;
        } else {
            double fp = ds_cf_freq[i] * p, cs = cos(fp), sn = sin(fp);
            v = (k[0] + k[1] * cs) + k[2] * sn;
            sl = ds_cf_freq[i] * (k[2] * cs - k[1] * sn);
        }
        if (v < best) {
            best = v;
            slope = sl;
        }
    }
    return slope;
}

static double ds_cf_ulp(double v) {
    double a = fabs(v);
    return nextafter(a, INFINITY) - a;
}

/* p moved towards the middle of [lo, hi] until g >= 0: one Newton step on the generated g
 * with the closed form's slope, then a doubling step (ClosedFormScalarSolver._nudge);
 * returns 1 (written to *out) or 0. */
static int ds_cf_nudge(ds_capsule *c, const double *x, double p, double lo, double hi,
                       double *out) {
    const struct ds_closed_mem *m = &c->parts.closed;
    double mid = lo + 0.5 * (hi - lo), gp = ds_g(c, x, p), direction, start, step, slope;
    int i;
    if (gp >= 0.0) {
        *out = p;
        return 1;
    }
    direction = mid > p ? 1.0 : -1.0;
    start = p;
    step = ds_cf_ulp(p);
    slope = ds_cf_slope(m->coef, p);
    if (isfinite(slope) && slope != 0.0) {
        double q = p - gp / slope;
        if ((q - p) * direction > 0.0 && (q - mid) * direction < 0.0 &&
            fabs(q - p) <= 1e-6 * (1.0 + fabs(p))) {
            double half = 0.5 * fabs(q - p), uq = ds_cf_ulp(q);
            if (ds_g(c, x, q) >= 0.0) {
                *out = q;
                return 1;
            }
            start = q;
            step = uq > half ? uq : half;
        }
    }
    for (i = 0; i < 64; ++i) {
        double cand = start + direction * step;
        if ((cand - mid) * direction >= 0.0) break;
        if (ds_g(c, x, cand) >= 0.0) {
            *out = cand;
            return 1;
        }
        step *= 2.0;
    }
    if (ds_g(c, x, mid) < 0.0) return 0;
    *out = mid;
    return 1;
}

static int ds_cf_solve(ds_capsule *c, const double *x, const double *uhp, double *u) {
    struct ds_closed_mem *m = &c->parts.closed;
    const double uh = uhp[0];
    double lo = isfinite(ds_lb[0]) ? ds_lb[0] : uh - DS_RADIUS;
    double hi = isfinite(ds_ub[0]) ? ds_ub[0] : uh + DS_RADIUS;
    int n, tries, k;
    if (!isfinite(ds_lb[0]) && isfinite(ds_ub[0])) lo = fmin(lo, ds_ub[0] - 2 * DS_RADIUS);
    if (isfinite(ds_lb[0]) && !isfinite(ds_ub[0])) hi = fmax(hi, ds_lb[0] + 2 * DS_RADIUS);
    n = ds_permissive_set(c, x, lo, hi);
    if (c->failed) return DS_EVAL_FAILED;
    if (n > 0) {
        memset(m->skip, 0, (size_t)n);
        for (tries = 0; tries < n; ++tries) {
            double best_d = INFINITY, a, b, p;
            int best = -1;
            for (k = 0; k < n; ++k) {
                double q, d;
                if (m->skip[k]) continue;
                q = uh < m->pieces[k][0] ? m->pieces[k][0]
                    : (uh > m->pieces[k][1] ? m->pieces[k][1] : uh);
                d = fabs(q - uh);
                if (d < best_d) {
                    best = k;
                    best_d = d;
                }
            }
            if (best < 0) break;
            a = m->pieces[best][0];
            b = m->pieces[best][1];
            p = uh < a ? a : (uh > b ? b : uh);
            if (ds_cf_nudge(c, x, p, a, b, u)) return c->failed ? DS_EVAL_FAILED : DS_MODIFIED;
            m->skip[best] = 1;
        }
    }
    /* refused, or K(x) empty in closed form: the exact grid search decides */
    return ds_grid_solve(c, x, uhp, u);
}

int ds_solve(ds_capsule *c, const double *x, const double *uh, double *u) {
#if DS_LEX1
    return ds_priority_finish(c, x, uh, u, ds_cf_solve(c, x, uh, u));
#else
    return ds_cf_solve(c, x, uh, u);
#endif
}

#endif
