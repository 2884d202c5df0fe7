"""Extended class-K functions used in eq. 3: Linear, Tanh, Custom, check_class_k."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from delayshield import Custom, Linear, NotClassKError, Tanh, check_class_k


def _arctan_alpha(level):
    return 0.5 * level + 0.1 * np.arctan(level)


def _eval_symbolic(alpha, values):
    """Apply ``alpha`` to an SX symbol and evaluate the expression numerically."""
    level = ca.SX.sym("l")
    expr = alpha(level)
    assert isinstance(expr, ca.SX)
    fun = ca.Function("alpha", [level], [expr])
    return np.array([float(fun(v)) for v in values])


LEVELS = np.array([-50.0, -3.0, -0.2, 0.0, 1e-3, 0.7, 2.0, 80.0])


# --------------------------------------------------------------------------- Linear
@pytest.mark.parametrize("a", [1e-9, 0.1, 0.5, 1, 1.0, np.float64(0.3), np.int64(1)])
def test_linear_accepts_gains_in_unit_interval(a):
    alpha = Linear(a)
    assert alpha.a == float(a)
    assert isinstance(alpha.a, float)
    assert alpha(2.0) == pytest.approx(2.0 * float(a), rel=1e-15)
    alpha.validate()


@pytest.mark.parametrize("a", [0, 0.0, -0.1, 1.01, 1.0 + 1e-12, np.nan, np.inf, -np.inf,
                               "x", None, True, [0.5]])
def test_linear_rejects_bad_gains(a):
    with pytest.raises(NotClassKError):
        Linear(a)


def test_linear_values_on_floats_arrays_and_symbols():
    alpha = Linear(0.25)
    assert alpha(4.0) == 1.0
    assert alpha(-2.0) == -0.5
    np.testing.assert_array_equal(alpha(LEVELS), 0.25 * LEVELS)
    np.testing.assert_allclose(_eval_symbolic(alpha, LEVELS), 0.25 * LEVELS, rtol=1e-15)


# --------------------------------------------------------------------------- Tanh
def test_tanh_values():
    alpha = Tanh(1.0, 2.0)
    assert alpha(2.0) == pytest.approx(2.0 * np.tanh(1.0), rel=1e-15)
    assert alpha(2.0) == pytest.approx(1.5231883119115297, rel=1e-14)
    assert alpha(0.0) == 0.0
    alpha = Tanh(0.4, 3.0)
    np.testing.assert_allclose(alpha(LEVELS), 0.4 * 3.0 * np.tanh(LEVELS / 3.0), rtol=1e-15)
    # saturates at a * s and has slope a at zero
    assert alpha(1e6) == pytest.approx(1.2, rel=1e-12)
    assert alpha(-1e6) == pytest.approx(-1.2, rel=1e-12)
    assert alpha(1e-6) / 1e-6 == pytest.approx(0.4, rel=1e-9)
    assert Tanh(0.5).scale == 1.0


@pytest.mark.parametrize("scale", [1.0, 2.0, 10.0])
def test_tanh_passes_its_own_validation(scale):
    # tanh is strictly increasing, tanh(0) = 0 and a s tanh(l / s) <= a l for l >= 0, so the
    # documented Tanh(a, scale) must pass validate() (HighOrderCBF calls it on every alpha).
    Tanh(0.5, scale).validate()
    Tanh(1.0, scale).validate()


def test_tanh_on_symbols():
    alpha = Tanh(0.7, 1.5)
    np.testing.assert_allclose(
        _eval_symbolic(alpha, LEVELS), 0.7 * 1.5 * np.tanh(LEVELS / 1.5), rtol=1e-14, atol=1e-16
    )


@pytest.mark.parametrize(
    "a, scale",
    [(0.0, 1.0), (-0.5, 1.0), (1.5, 1.0), (np.nan, 1.0), (np.inf, 1.0),
     (0.5, 0.0), (0.5, -1.0), (0.5, np.inf), (0.5, np.nan)],
)
def test_tanh_rejects_bad_parameters(a, scale):
    with pytest.raises(NotClassKError):
        Tanh(a, scale)


@pytest.mark.parametrize("a, scale", [("x", 1.0), (0.5, "y")])
def test_tanh_rejects_non_numbers_with_not_class_k_error(a, scale):
    # Linear("x") raises NotClassKError; Tanh should reject a non-number the same way.
    with pytest.raises(NotClassKError):
        Tanh(a, scale)


# --------------------------------------------------------------------------- Custom
def test_custom_accepts_arctan_alpha():
    alpha = Custom(_arctan_alpha)
    assert alpha(1.0) == pytest.approx(0.5 + 0.1 * np.pi / 4, rel=1e-14)
    assert isinstance(alpha(1.0), float)
    np.testing.assert_allclose(alpha(LEVELS), _arctan_alpha(LEVELS), rtol=1e-14)
    grid = np.array([[0.0, 1.0], [-2.0, 5.0]])
    out = alpha(grid)
    assert out.shape == (2, 2)
    np.testing.assert_allclose(out, _arctan_alpha(grid), rtol=1e-14)
    np.testing.assert_allclose(_eval_symbolic(alpha, LEVELS), _arctan_alpha(LEVELS), rtol=1e-14)


def test_custom_accepts_casadi_math():
    alpha = Custom(lambda level: 0.3 * level + 0.1 * ca.tanh(level))
    assert alpha(2.0) == pytest.approx(0.6 + 0.1 * np.tanh(2.0), rel=1e-14)


@pytest.mark.parametrize(
    "fn, what",
    [
        (lambda level: level + 0.1, "alpha\\(0\\)"),
        (lambda level: 0.5 * level + 1e-6, "alpha\\(0\\)"),
        (lambda level: -level, "increasing"),
        (lambda level: 0.5 * np.sin(level), "increasing"),
        (lambda level: 0.5 * level * np.cos(level), "increasing"),
        (lambda level: 0.01 * level**2, "increasing"),
        # flat on [-0.5, 0.5], so not strictly increasing near 0
        (lambda level: 0.5 * (ca.fmax(level - 0.5, 0) + ca.fmin(level + 0.5, 0)), "increasing"),
        (lambda level: 2 * level, "alpha\\(l\\) <= l"),
        (lambda level: 1.01 * level, "alpha\\(l\\) <= l"),
        (lambda level: 0.5 * level**3, "alpha\\(l\\) <= l"),
    ],
)
def test_custom_rejects_non_class_k(fn, what):
    with pytest.raises(NotClassKError, match=what):
        Custom(fn)


def test_custom_sample_range_limits_the_check():
    # 0.5 l + 0.1 sin(l) is increasing everywhere; 0.5 l - 0.6 sin(l) only near zero (|l|<~0.58
    # gives a negative derivative 0.5 - 0.6 cos(l) < 0), so it must be rejected.
    Custom(lambda level: 0.5 * level + 0.1 * np.sin(level))
    with pytest.raises(NotClassKError, match="increasing"):
        Custom(lambda level: 0.5 * level - 0.6 * np.sin(level))


def test_custom_non_callable_raises():
    with pytest.raises(Exception, match="callable"):
        Custom(3.0)


# --------------------------------------------------------------------------- check_class_k
def test_check_class_k_on_plain_callables():
    check_class_k(lambda level: 0.5 * level)
    check_class_k(np.arctan)
    with pytest.raises(NotClassKError, match="alpha\\(0\\)"):
        check_class_k(np.cos)
    with pytest.raises(NotClassKError, match="<= l"):
        check_class_k(np.sinh)
    with pytest.raises(NotClassKError, match="callable"):
        check_class_k(0.5)


def test_check_class_k_scalar_only_callable():
    # a callable that only works on Python floats is evaluated pointwise
    def scalar_only(level):
        return 0.5 * float(level)

    check_class_k(scalar_only)

    def not_monotone(level):
        return 0.5 * float(level) if level < 10 else 0.0

    with pytest.raises(NotClassKError, match="increasing"):
        check_class_k(not_monotone)


# --------------------------------------------------------------------------- the proof
def _late_alpha(v):
    """Passes the sampled check (|l| <= 100) and exceeds the identity beyond l = 900:
    alpha(l) = 1.1 l - 90 for l >= 150 (review R1)."""
    return 0.5 * v + 0.6 * np.maximum(v - 150.0, 0.0)


def test_linear_and_tanh_satisfy_the_identity_bound_by_their_form():
    from delayshield.classk import prove_below_identity

    for alpha in (Linear(0.3), Linear(1.0), Tanh(0.8, 20.0)):
        proof = prove_below_identity(alpha)
        assert proof.status == "exact" and proof.upto == proof.proven_upto == np.inf


@pytest.mark.parametrize("fn", [
    _arctan_alpha,
    lambda v: 0.05 * v + 0.05 * np.tanh(v),
    lambda v: 0.5 * v + 0.1 * np.sin(v),           # g' = 0.5 - 0.1 cos >= 0.4
    lambda v: 0.5 * v + 0.4 - 0.4 / (1 + v * v),    # g' < 0 near 1: branch and bound
    lambda v: v,                                    # the identity itself: g = 0
])
def test_custom_alphas_are_proven_below_the_identity_for_every_level(fn):
    """alpha(l) <= l on [0, inf) by interval arithmetic: the gap's derivative is >= 0
    from g(0) = 0 on, or a branch and bound bounds min g >= 0 on a piece (the largest
    double is the last finite edge: every finite level)."""
    from delayshield.classk import prove_below_identity

    proof = prove_below_identity(Custom(fn))
    assert proof.status == "proven" and proof.counterexample is None
    assert proof.proven_upto >= 1e307


def test_a_proof_stops_where_the_enclosures_overflow():
    """The same alpha as 0.5 v + 0.4 - 0.4 / (1 + v^2), written v^2 / (1 + v^2): beyond
    1e154 its enclosure is inf / inf; the proof says how far it got."""
    from delayshield.classk import prove_below_identity

    proof = prove_below_identity(Custom(lambda v: 0.5 * v + 0.4 * v * v / (1 + v * v)))
    assert proof.status == "sampled" and proof.counterexample is None
    assert 1e150 < proof.proven_upto < np.inf and "proven for 0 <= l <=" in proof.reason


def test_an_alpha_above_the_identity_beyond_its_samples_is_caught_by_the_proof():
    """Review R1: the sampled check (|l| <= 100) passes; the proof finds a level where
    alpha(l) > l, proven (the point enclosure of l - alpha(l) is below 0); on levels that
    stay below 900 the same alpha is proven."""
    from delayshield.classk import prove_below_identity

    alpha = Custom(_late_alpha)  # the sampled check passes
    proof = prove_below_identity(alpha)
    assert proof.status == "sampled" and proof.counterexample is not None
    assert proof.counterexample > 900.0 and alpha(proof.counterexample) > proof.counterexample
    assert proof.proven_upto <= 900.0 and "alpha(" in proof.reason
    assert prove_below_identity(alpha, upto=850.0).status == "proven"
    assert prove_below_identity(alpha, upto=-1.0).status == "proven"  # never >= 0


def test_a_barrier_reports_its_alphas_proofs_and_warns_when_only_sampled():
    """HighOrderCBF bounds each level over the whole state space (interval arithmetic on
    (-inf, inf)^n) and proves alpha(l) <= l up to there: h = 100 - x^2 never exceeds
    100, so the late alpha is proven for it; h = -x is unbounded, and the barrier warns
    with the violation."""
    import warnings

    from delayshield import ClassKWarning, DiscreteSystem, HighOrderCBF

    system = DiscreteSystem(lambda x, u: [x[0] + u[0]], 1, 1, input_bounds=(-1.0, 1.0))
    alpha = Custom(_late_alpha)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ClassKWarning)
        bounded = HighOrderCBF(system, lambda x: 100.0 - x[0] ** 2, [alpha])
        exact = HighOrderCBF(system, lambda x: 1.0 - x[0], [0.3])
        smooth = HighOrderCBF(system, lambda x: 1.0 - x[0], [Custom(_arctan_alpha)])
    assert bounded.class_k_status == "proven" and bounded.class_k_proofs[0].upto <= 100.0 + 1e-9
    assert exact.class_k_status == "exact" and smooth.class_k_status == "proven"
    with pytest.warns(ClassKWarning, match="violates alpha"):
        loose = HighOrderCBF(system, lambda x: -x[0], [alpha])
    assert loose.class_k_status == "sampled" and loose.class_k_proofs[0].upto == np.inf
    jumps = Custom(lambda v: np.where(v > 0, 0.5 * v, 0.2 * v))  # no derivative argument
    with pytest.warns(ClassKWarning, match="on samples"):
        HighOrderCBF(system, lambda x: 1.0 - x[0], [jumps])
