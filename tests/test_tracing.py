"""Tracing user functions (``delayshield._tracing``): free symbols and validation helpers."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from delayshield import DiscreteSystem, HighOrderCBF, TracingError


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
