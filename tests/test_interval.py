"""Interval enclosures of CasADi graphs (delayshield.interval): every supported operation
contains the exact real result, checked against ball arithmetic (python-flint's arb at 200
bits) at the box's corners, its centre and random points, and on degenerate boxes (the
tightest case, where only the outward rounding keeps the exact value inside)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import delayshield as ds
from delayshield.interval import IntervalFunction, UnsupportedOperationError

flint = pytest.importorskip("flint")
flint.ctx.prec = 200
arb = flint.arb

A, B = ca.SX.sym("a"), ca.SX.sym("b")

# name, casadi expression in (a, b), arb function, domain of a, domain of b
CASES = [
    ("add", A + B, lambda a, b: a + b, (-5, 5), (-5, 5)),
    ("sub", A - B, lambda a, b: a - b, (-5, 5), (-5, 5)),
    ("mul", A * B, lambda a, b: a * b, (-5, 5), (-5, 5)),
    ("div", A / B, lambda a, b: a / b, (-5, 5), (0.1, 5)),
    ("neg", -A, lambda a, b: -a, (-5, 5), (0, 0)),
    ("sq", A**2, lambda a, b: a * a, (-5, 5), (0, 0)),
    ("cube", A**3, lambda a, b: a**3, (-3, 3), (0, 0)),
    ("inv", 1 / A, lambda a, b: 1 / a, (0.1, 5), (0, 0)),
    ("sqrt", ca.sqrt(A), lambda a, b: a.sqrt(), (0, 9), (0, 0)),
    ("constpow", ca.constpow(A, 2.5), lambda a, b: a ** arb(2.5), (0, 4), (0, 0)),
    ("pow", A**B, lambda a, b: a**b, (0.1, 4), (-2, 2)),
    ("exp", ca.exp(A), lambda a, b: a.exp(), (-20, 20), (0, 0)),
    ("expm1", ca.expm1(A), lambda a, b: a.expm1(), (-5, 5), (0, 0)),
    ("log", ca.log(A), lambda a, b: a.log(), (1e-3, 50), (0, 0)),
    ("log1p", ca.log1p(A), lambda a, b: a.log1p(), (-0.9, 50), (0, 0)),
    ("sin", ca.sin(A), lambda a, b: a.sin(), (-20, 20), (0, 0)),
    ("cos", ca.cos(A), lambda a, b: a.cos(), (-20, 20), (0, 0)),
    ("tan", ca.tan(A), lambda a, b: a.tan(), (-1.5, 1.5), (0, 0)),
    ("asin", ca.asin(A), lambda a, b: a.asin(), (-1, 1), (0, 0)),
    ("acos", ca.acos(A), lambda a, b: a.acos(), (-1, 1), (0, 0)),
    ("atan", ca.atan(A), lambda a, b: a.atan(), (-20, 20), (0, 0)),
    ("sinh", ca.sinh(A), lambda a, b: a.sinh(), (-10, 10), (0, 0)),
    ("cosh", ca.cosh(A), lambda a, b: a.cosh(), (-10, 10), (0, 0)),
    ("tanh", ca.tanh(A), lambda a, b: a.tanh(), (-10, 10), (0, 0)),
    ("asinh", ca.asinh(A), lambda a, b: a.asinh(), (-10, 10), (0, 0)),
    ("acosh", ca.acosh(A), lambda a, b: a.acosh(), (1, 10), (0, 0)),
    ("atanh", ca.atanh(A), lambda a, b: a.atanh(), (-0.99, 0.99), (0, 0)),
    ("erf", ca.erf(A), lambda a, b: a.erf(), (-4, 4), (0, 0)),
    ("fabs", ca.fabs(A), lambda a, b: abs(a), (-5, 5), (0, 0)),
    ("fmin", ca.fmin(A, B), lambda a, b: a if a < b else b, (-5, 5), (-5, 5)),
    ("fmax", ca.fmax(A, B), lambda a, b: a if a > b else b, (-5, 5), (-5, 5)),
    ("atan2", ca.atan2(A, B), lambda a, b: arb.atan2(a, b), (-5, 5), (0.1, 5)),
    ("hypot", ca.hypot(A, B), lambda a, b: (a * a + b * b).sqrt(), (-5, 5), (-5, 5)),
    ("composite", ca.sin(A * B) * ca.exp(-A**2) + ca.sqrt(1 + B**2) / (2 + ca.cos(A)),
     lambda a, b: (a * b).sin() * (-(a * a)).exp() + (1 + b * b).sqrt() / (2 + a.cos()),
     (-3, 3), (-3, 3)),
]


def _contains(lo: float, hi: float, exact) -> bool:
    return bool(arb(lo) <= exact) and bool(exact <= arb(hi))


@pytest.mark.parametrize("name, expr, exact, dom_a, dom_b", CASES, ids=[c[0] for c in CASES])
def test_every_operation_encloses_the_exact_value(name, expr, exact, dom_a, dom_b):
    fn = IntervalFunction(ca.Function(name, [A, B], [expr]))
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    n = 60
    a0 = rng.uniform(*dom_a, n)
    widths = rng.choice([0, 0.01, 0.3], (2, n)) * rng.uniform(0, 1, (2, n))
    a1 = np.minimum(a0 + widths[0] * (dom_a[1] - dom_a[0]), dom_a[1])
    b0 = rng.uniform(*dom_b, n)
    b1 = np.minimum(b0 + widths[1] * (dom_b[1] - dom_b[0]), dom_b[1])
    (lo,), (hi,) = fn([a0, b0], [a1, b1])
    lo, hi = lo[:, 0, 0], hi[:, 0, 0]
    assert np.all(lo <= hi)
    for i in range(n):
        for sa, sb in ((0, 0), (1, 1), (0, 1), (1, 0), (0.5, 0.5), (rng.uniform(), rng.uniform())):
            pa, pb = a0[i] + sa * (a1[i] - a0[i]), b0[i] + sb * (b1[i] - b0[i])
            pa, pb = min(max(pa, a0[i]), a1[i]), min(max(pb, b0[i]), b1[i])
            value = exact(arb(float(pa)), arb(float(pb)))
            assert _contains(lo[i], hi[i], value), (name, pa, pb, lo[i], hi[i], value)


@settings(max_examples=40, deadline=None)
@given(st.floats(-1e3, 1e3), st.floats(0, 10))
def test_sine_extrema_are_included_whatever_the_rounding_of_pi(c, width):
    fn = IntervalFunction(ca.Function("s", [A], [ca.sin(A)]))
    (lo,), (hi,) = fn([np.array([c])], [np.array([c + width])])
    k_max = math.floor((c + width - math.pi / 2) / (2 * math.pi))
    if math.pi / 2 + 2 * math.pi * k_max >= c:  # a maximum lies in the box
        assert hi[0, 0, 0] == 1.0
    assert -1.0 <= lo[0, 0, 0] <= hi[0, 0, 0] <= 1.0


def test_pow_with_a_negative_base_and_a_varying_exponent_encloses_the_model():
    """``x^y`` is defined for a negative base and an integer ``y`` (``(-2)^3 = -8`` in the
    model); an exponent that is not one constant for every box once took ``exp(y log x)``
    on the base clipped to ``x >= 0``, ``[0, 1]`` here, which misses -8 (review R1)."""
    fn = IntervalFunction(ca.Function("p", [A, B], [A**B]))
    model = ca.Function("p", [A, B], [A**B])
    (lo,), (hi,) = fn([np.array([-2.0, 0.5]), np.array([2.9, 2.0])],
                      [np.array([1.0, 2.0]), np.array([3.1, 2.0])])
    assert float(model(-2.0, 3.0)) == -8.0
    assert lo[0, 0, 0] <= -8.0 <= hi[0, 0, 0]
    assert lo[1, 0, 0] <= 0.25 and 4.0 <= hi[1, 0, 0] < 4.01   # a positive base: tight


def test_division_by_an_interval_containing_zero_is_unbounded():
    fn = IntervalFunction(ca.Function("d", [A, B], [A / B]))
    (lo,), (hi,) = fn([np.array([1.0]), np.array([-1.0])], [np.array([2.0]), np.array([1.0])])
    assert lo[0, 0, 0] == -math.inf and hi[0, 0, 0] == math.inf


def test_jacobians_and_their_sparsity_are_dense_outputs():
    x = ca.SX.sym("x", 2)
    e = ca.vertcat(x[0] * x[1], ca.sin(x[0]))
    fn = IntervalFunction(ca.Function("j", [x], [ca.jacobian(e, x)]))
    (lo,), (hi,) = fn([np.array([[0.5, 2.0]])], [np.array([[0.5, 2.0]])])
    exact = np.array([[2.0, 0.5], [math.cos(0.5), 0.0]])
    assert lo.shape == (1, 2, 2)
    assert np.all(lo[0] <= exact) and np.all(exact <= hi[0])
    assert lo[0, 1, 1] == hi[0, 1, 1] == 0.0        # a structural zero is exact
    assert np.all(hi[0] - lo[0] <= 1e-12)


def test_discontinuous_operations_are_reported():
    fn = IntervalFunction(ca.Function("f", [A], [ca.if_else(A > 0, A, -A) + ca.floor(A)]))
    assert {"floor"} <= fn.discontinuous_ops
    assert not IntervalFunction(ca.Function("g", [A], [ca.fmax(A, 0)])).discontinuous_ops


def test_unsupported_operations_are_refused_with_their_name():
    with pytest.raises(UnsupportedOperationError, match="fmod"):
        IntervalFunction(ca.Function("f", [A], [ca.fmod(A, 2.0)]))
    assert issubclass(UnsupportedOperationError, ds.InvalidInputError)


def test_a_box_with_lo_above_hi_is_refused():
    fn = IntervalFunction(ca.Function("f", [A], [A]))
    with pytest.raises(ds.InvalidInputError, match="lo <= hi"):
        fn([np.array([1.0])], [np.array([0.0])])
