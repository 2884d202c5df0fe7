"""_fast.py: buffered CasADi calls; one object shared by threads never mixes their data."""

from __future__ import annotations

import sys
import threading

import casadi as ca
import numpy as np
import pytest

from delayshield._fast import FastFunction


def test_fast_function_equals_the_casadi_call():
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2, 2)
    fn = ca.Function("f", [x, y], [ca.sin(x) * ca.sum1(ca.vec(y)), y @ x[:2]])
    fast = FastFunction(fn)
    xv, yv = np.array([0.1, -2.0, 3.0]), np.array([[1.0, 2.0], [3.0, 4.0]])
    ref = fn(xv, yv)
    out = fast(xv, yv)
    np.testing.assert_array_equal(out[0], np.asarray(ref[0]).ravel())
    np.testing.assert_array_equal(out[1], np.asarray(ref[1]).ravel())
    assert fast(None, yv)[0] is out[0]  # None keeps the input; outputs are internal views


def test_fast_function_refuses_a_casadi_external():
    """Generated libraries are called through their capsule (native/caller.py), never
    through casadi.external, whose static memory slots run out (issue 18)."""
    class External:  # what FastFunction sees of a casadi.external
        def n_in(self):
            return 0

        def class_name(self):
            return "GenericExternal"

        def name(self):
            return "ds_filter"

    with pytest.raises(ValueError, match="external"):
        FastFunction(External())  # type: ignore[arg-type]


def test_one_fast_function_shared_by_threads_keeps_their_data_apart():
    """Four threads evaluate one object at once (a DiscreteSystem stepped by parallel
    simulations); each must read its own answer, never another thread's."""
    x = ca.SX.sym("x", 4)
    fn = ca.Function("f", [x], [3.0 * x + 1.0])
    fast = FastFunction(fn)
    errors: list[str] = []

    def worker(k):
        v = np.full(4, float(k))
        for _ in range(3000):
            out = fast(v)[0]
            if not np.array_equal(out, 3.0 * v + 1.0):
                errors.append(f"thread {k} read {out.tolist()}")
                return

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as the interpreter can
    try:
        threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    finally:
        sys.setswitchinterval(old)
    assert errors == []
