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
