"""Tracing user functions (``delayshield._tracing``): free symbols and validation helpers."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from delayshield import (
    DiscreteSystem,
    HighOrderCBF,
    InvalidInputError,
    NonFiniteError,
    TracingError,
)
from delayshield._tracing import as_nominal_output


@pytest.fixture(scope="module")
def integrator():
    return DiscreteSystem(lambda x, u: [x[0] + 0.1 * u[0]], n_x=1, n_u=1)


# ---------------------------------------------------------------- free symbols (issue #9)
@pytest.mark.parametrize("kind", [ca.SX, ca.MX], ids=["SX", "MX"])
def test_free_symbol_in_model_raises_tracing_error(kind):
    def f(x, u):
        return x + kind.sym("p") * u

    with pytest.raises(TracingError, match=r"f\(x, u\).*free CasADi symbol.*\bp\b") as info:
        DiscreteSystem(f, n_x=1, n_u=1)
    assert "constant" in str(info.value) and "closure" in str(info.value)


@pytest.mark.parametrize("kind", [ca.SX, ca.MX], ids=["SX", "MX"])
def test_free_symbol_in_barrier_raises_tracing_error(integrator, kind):
    def h(x):
        return 1.0 - kind.sym("c") * x[0]

    with pytest.raises(TracingError, match=r"h\(x\).*free CasADi symbol.*\bc\b"):
        HighOrderCBF(integrator, h, alphas=[0.5])


def test_free_symbols_are_all_named():
    p, q = ca.SX.sym("p"), ca.SX.sym("q")

    with pytest.raises(TracingError, match=r"p.*q|q.*p"):
        DiscreteSystem(lambda x, u: [x[0] + p * u[0] + q], n_x=1, n_u=1)


def test_returned_mx_symbol_raises_tracing_error():
    with pytest.raises(TracingError, match=r"free CasADi symbol.*\bk\b"):
        DiscreteSystem(lambda x, u: [x[0], ca.MX.sym("k")], n_x=2, n_u=1)


def test_parameter_as_closure_constant_traces():
    p = 0.3
    system = DiscreteSystem(lambda x, u: x + p * u, n_x=1, n_u=1)
    assert system.step([1.0], [2.0]).tolist() == pytest.approx([1.6])


def test_free_symbol_as_dm_constant_traces():
    gain = ca.DM(0.5)
    system = DiscreteSystem(lambda x, u: x + gain * u, n_x=1, n_u=1)
    assert system.step([1.0], [2.0]).tolist() == pytest.approx([2.0])
    assert np.isfinite(system.step([0.0], [0.0])).all()


# ---------------------------------------------------------------- as_nominal_output (issue #9)
@pytest.mark.parametrize(
    ("raw", "n_u", "expected"),
    [
        (0.5, 1, [0.5]),
        (np.float64(-2.0), 1, [-2.0]),
        (np.float32(0.25), 1, [0.25]),
        (3, 1, [3.0]),
        (np.int64(-4), 1, [-4.0]),
        (np.array(1.5), 1, [1.5]),
        (np.array([1.0, 2.0]), 2, [1.0, 2.0]),
        (np.array([1, 2], dtype=np.int32), 2, [1.0, 2.0]),
        (np.array([1.0, 2.0], dtype=np.float32), 2, [1.0, 2.0]),
        ([1.0, 2.0], 2, [1.0, 2.0]),
        ((1, 2.5), 2, [1.0, 2.5]),
        (np.array([[1.0], [2.0]]), 2, [1.0, 2.0]),
        (np.array([[1.0, 2.0]]), 2, [1.0, 2.0]),
        (ca.DM([0.5, -0.5]), 2, [0.5, -0.5]),
        (np.array([np.float32(1.0), 2], dtype=object), 2, [1.0, 2.0]),
    ],
)
def test_as_nominal_output_accepts_real_vectors(raw, n_u, expected):
    out = as_nominal_output(raw, n_u)
    assert out.dtype == np.float64 and out.shape == (n_u,)
    assert out.tolist() == expected


def test_as_nominal_output_returns_a_copy():
    raw = np.array([1.0, 2.0])
    out = as_nominal_output(raw, 2)
    raw[0] = 99.0
    assert out.tolist() == [1.0, 2.0]
    raw32 = np.array([[3.0]])
    out = as_nominal_output(raw32, 1)
    raw32[0, 0] = 0.0
    assert out.tolist() == [3.0]


def test_as_nominal_output_refuses_none_with_the_expected_shape():
    with pytest.raises(InvalidInputError) as info:
        as_nominal_output(None, 2)
    assert not isinstance(info.value, NonFiniteError)
    assert str(info.value) == (
        "nominal(x) returned None; it must return a (2,) array of numbers")


@pytest.mark.parametrize(
    "raw",
    ["1.0", b"1.0", bytearray(b"1"), True, np.bool_(False), np.array([True]), [True],
     1 + 2j, np.array([1 + 0j]), object(), {"u": 1.0}, [None], ["1.0"], [1.0, "x"],
     np.array(["1.0"])],
    ids=lambda v: type(v).__name__,
)
def test_as_nominal_output_refuses_non_numbers(raw):
    pattern = r"nominal\(x\) returned .*; it must return a \(1,\) array of numbers"
    with pytest.raises(InvalidInputError, match=pattern) as info:
        as_nominal_output(raw, 1)
    assert not isinstance(info.value, NonFiniteError)


@pytest.mark.parametrize(
    ("raw", "n_u"),
    [(0.5, 2), ([1.0, 2.0, 3.0], 2), (np.zeros(4), 2), (np.zeros((2, 2)), 4), ([], 1),
     (np.zeros((1, 1, 2)), 2)],
)
def test_as_nominal_output_refuses_wrong_shapes(raw, n_u):
    with pytest.raises(InvalidInputError, match=rf"must return shape \({n_u},\), got shape"):
        as_nominal_output(raw, n_u)


@pytest.mark.parametrize(
    "raw", [float("nan"), float("inf"), np.array([0.0, -np.inf]), [np.nan, 1.0], 10**400],
    ids=["nan", "inf", "array-inf", "list-nan", "huge-int"],
)
def test_as_nominal_output_refuses_non_finite(raw):
    n_u = 1 if np.ndim(raw) == 0 else 2
    with pytest.raises(NonFiniteError, match=r"nominal\(x\)"):
        as_nominal_output(raw, n_u)


def test_as_nominal_output_names_the_function_and_the_state():
    with pytest.raises(NonFiniteError,
                       match=r"policy\(obs\) must be finite, got \[nan\] at \[1\.0, 2\.0\]"):
        as_nominal_output(np.array([np.nan]), 1, "policy(obs)", state=np.array([1.0, 2.0]))
    with pytest.raises(InvalidInputError, match=r"H\(x\) returned None at \[0\.5\]"):
        as_nominal_output(None, 1, "H(x)", state=np.array([0.5]))


def test_as_nominal_output_reports_a_failing_array_protocol():
    class Broken:
        def __array__(self, *args, **kwargs):
            raise RuntimeError("device array not readable")

    with pytest.raises(InvalidInputError, match="Broken that is not an array of numbers"):
        as_nominal_output(Broken(), 1)


@pytest.mark.parametrize("raw", [np.array([1e308, 1e308]), [1e308, 1e308], (1e308, 1e308)],
                         ids=["array", "list", "tuple"])
def test_as_nominal_output_fast_path_sum_overflow_is_not_a_false_alarm(raw):
    assert as_nominal_output(raw, 2).tolist() == [1e308, 1e308]


@pytest.mark.parametrize(
    "raw", [np.array([np.inf, -np.inf]), [np.inf, -np.inf], (1.0, np.nan), [np.inf, 1.0]],
    ids=["array-inf-minus-inf", "list-inf-minus-inf", "tuple-nan", "list-inf"],
)
def test_as_nominal_output_fast_paths_refuse_non_finite(raw):
    with pytest.raises(NonFiniteError):
        as_nominal_output(raw, 2)
