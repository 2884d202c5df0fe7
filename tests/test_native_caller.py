"""native/caller.py: a capsule per caller, checked calls, no library opened by its path.

The regression test of the SIGSEGV of issue 18 (``shared/repro/segfault_two_inputs``): two
controllers with Python nominals have the same step spec, hence the same library; the
second ``casadi.external`` of its generated ``nlpsol`` found CasADi's static memory slots
exhausted and indexed ``mem[-1]``. Now every caller owns a capsule with checked slots.
"""

from __future__ import annotations

import gc

import casadi as ca
import numpy as np
import pytest

import delayshield as ds
from delayshield import native
from delayshield.native import build, status

needs_cc = pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler")

# -- the reproducer (p1_hr_double_integrator.py, condensed) ------------------------------
DT = 0.2
A = np.array([[1, 0, DT, 0], [0, 1, 0, DT], [0, 0, 1, 0], [0, 0, 0, 1]], float)
B = np.array([[0.5 * DT**2, 0], [0, 0.5 * DT**2], [DT, 0], [0, DT]], float)
X0 = np.array([-5.0, -5.0, 0.0, 0.0])
OBS, R, GAMMA = np.array([-2.0, -2.25]), 1.5, 0.4
IPOPT = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"}


def _system_and_barrier():
    system = ds.DiscreteSystem(
        lambda x, u: [x[0] + DT * x[2] + 0.5 * DT**2 * u[0], x[1] + DT * x[3] + 0.5 * DT**2 * u[1],
                      x[2] + DT * u[0], x[3] + DT * u[1]],
        n_x=4, n_u=2, input_bounds=([-1, -1], [1, 1]))
    barrier = ds.HighOrderCBF(system, lambda x: (x[0] - OBS[0])**2 + (x[1] - OBS[1])**2 - R**2,
                              alphas=[ds.Linear(GAMMA)])
    return system, barrier


def make_dclf(with_cbf=True):
    """DCLF(-DCBF) QP nominal: a casadi.nlpsol (IPOPT) called from Python."""
    x, w = ca.SX.sym("x", 4), ca.SX.sym("w", 3)
    u, d = w[:2], w[2]
    xn = ca.DM(A) @ x + ca.DM(B) @ u
    P = ca.DM(100 * np.eye(4))
    V, Vn = ca.bilin(P, x, x), ca.bilin(P, xn, xn)
    g, lbg, ubg = [Vn - V + 1.0 * V - d], [-ca.inf], [0]  # V(x+) - V(x) + alpha V(x) <= d
    if with_cbf:
        bb, bn = ca.sumsqr(x[:2] - OBS) - R**2, ca.sumsqr(xn[:2] - OBS) - R**2
        g.append(bn - bb + GAMMA * bb)
        lbg.append(0)
        ubg.append(ca.inf)
    solver = ca.nlpsol("s", "ipopt", {"x": w, "p": x, "f": ca.sumsqr(u) + 1e3 * d**2,
                                      "g": ca.vertcat(*g)}, IPOPT)

    def nominal(xv):
        sol = solver(x0=[0, 0, 0], p=xv, lbx=[-1, -1, -ca.inf], ubx=[1, 1, ca.inf], lbg=lbg,
                     ubg=ubg)
        return np.array(sol["x"]).ravel()[:2]

    return nominal


def make_mpc(with_cbf=False, N=8):
    """An Opti MPC (IPOPT) as a Function, without the CBF rows: it runs at the obstacle."""
    opti = ca.Opti()
    X, U, x0 = opti.variable(4, N + 1), opti.variable(2, N), opti.parameter(4)
    opti.subject_to(X[:, 0] == x0)
    cost = 0
    for i in range(N):
        opti.subject_to(opti.bounded(-5, X[:, i], 5))
        opti.subject_to(opti.bounded(-1, U[:, i], 1))
        opti.subject_to(X[:, i + 1] == ca.DM(A) @ X[:, i] + ca.DM(B) @ U[:, i])
        cost += 10 * ca.sumsqr(X[:, i]) + ca.sumsqr(U[:, i])
        if with_cbf:
            bb = ca.sumsqr(X[:2, i] - OBS) - R**2
            opti.subject_to(ca.sumsqr(X[:2, i + 1] - OBS) - R**2 - bb + GAMMA * bb >= 0)
    opti.minimize(cost + 100 * ca.sumsqr(X[:, N]))
    opti.solver("ipopt", IPOPT)
    f = opti.to_function("mpc", [x0], [U[:, 0]])
    return lambda xv: np.array(f(xv)).ravel()


def run(nominal, steps, **shield):
    system, barrier = _system_and_barrier()
    kw = {"shield": ds.Shield([barrier], **shield)} if shield else {}
    ctrl = ds.SafeController(system, barrier, nominal, delay=0, **kw)
    return ctrl, ds.simulate(system, ctrl, x0=X0, steps=steps, delay=0)


def _assert_honest(ctrl, traj):
    """Every step reported certified has psi_r >= margin - tol at the input it returned."""
    shield = ctrl.shield
    for t in np.flatnonzero(traj.certified):
        assert shield.psi(traj.predicted_states[t], traj.inputs[t]) >= shield.margin - shield.tol


@needs_cc
def test_two_input_reproducer_variants_run_to_the_end_and_report_honestly():
    """Variants A-D of repro_segfault.py (B and D died with SIGSEGV, 4 of 4 runs)."""
    mpc = make_mpc()
    runs = []
    # A: IPOPT solvers built (and B, C, D: a first controller run) before the MPC run
    make_dclf(True)
    make_dclf(False)
    make_mpc(True)
    runs.append(run(mpc, 20))
    runs.append(run(make_dclf(False), 12))                                      # B, first
    runs.append(run(mpc, 20))                                                   # B
    runs.append(run(lambda x: np.clip(-0.5 * x[:2] - x[2:], -1, 1), 12))        # C, first
    runs.append(run(mpc, 20))                                                   # C
    runs.append(run(mpc, 20))                                                   # D, twice
    for ctrl, traj in runs:
        assert ctrl.backend == "compiled"
        _assert_honest(ctrl, traj)
    mpc_runs = [runs[i][1] for i in (0, 2, 4, 5)]
    for traj in mpc_runs:  # the MPC drives at the obstacle: no permissive input at step 8
        assert traj.stop_reason == "no_permissive_input" and traj.certified.all()
        np.testing.assert_array_equal(traj.states, mpc_runs[0].states)
    # the shared library: one per spec, one capsule per controller
    assert runs[1][0].compiled.library is runs[2][0].compiled.library
    assert len({c.compiled.capsule for c, _ in runs}) == len(runs)
    # best effort: the run goes on, uncertified steps are reported as such
    ctrl, traj = run(mpc, 20, on_infeasible="best_effort")
    assert traj.stop_reason == "completed" and not traj.certified.all()
    _assert_honest(ctrl, traj)


@needs_cc
def test_exhausted_memory_slots_raise_instead_of_crashing(monkeypatch):
    """A build with 2 slots per nlpsol: a third caller gets NativeLibraryError (DS_NO_SLOT),
    never mem[-1]; a freed caller gives its slot back."""
    monkeypatch.setattr(build, "MAX_CAPSULES", 2)
    _, barrier = _system_and_barrier()
    first = [ds.Shield([barrier]).compile() for _ in range(2)]
    assert "-DCASADI_MAX_NUM_THREADS=2" in native.compile_flags()
    with pytest.raises(ds.NativeLibraryError, match="NO_SLOT"):
        ds.Shield([barrier]).compile()
    del first[0]
    gc.collect()
    again = ds.Shield([barrier]).compile()
    assert again.filter([0.0, 0.0, 0.0, 0.0], [0.0, 0.0]).certified


@needs_cc
def test_no_library_is_opened_by_its_path(monkeypatch):
    """The compiled nlpsol runs through the verified handle, never casadi.external."""
    def refuse(*args, **kwargs):
        raise AssertionError("casadi.external opened a library by its path")

    monkeypatch.setattr(ca, "external", refuse)
    _, barrier = _system_and_barrier()
    # the CasADi-NLP multi-start (the default for two inputs is the sequential projection)
    shield = ds.Shield([barrier], solver="multistart", on_infeasible="best_effort")
    fast = shield.compile()
    assert isinstance(shield.solver.local_solver._fast, native.NativeFunction)
    active = fast.filter([-2.0, -0.5, 0.0, -0.5], [0.0, 0.0])    # the shield projects
    assert active.modified and active.certified
    x = [-2.0, -0.5, 0.0, -1.0]                                  # too fast: best effort
    stuck = fast.filter(x, [0.0, 0.0])
    assert not stuck.certified and not stuck.feasible
    assert stuck.psi == shield.psi(x, stuck.u) >= shield.psi(x, [0.0, 1.0]) - 1e-12


@needs_cc
def test_batched_arrays_are_checked_before_c_reads_them(unicycle_system, unicycle_barrier):
    ctrl = ds.SafeController(unicycle_system, unicycle_barrier, ds.systems.unicycle.nominal,
                             delay=1, backend="compiled")
    call = ctrl.compiled
    n = 4
    X, BUF = np.zeros((n, 3)), np.zeros((n, call.buffer_size))
    OUT, st, alive = np.zeros((n, call.out_size)), np.zeros(n, np.int32), np.ones(n, np.int32)
    X[:, 0] = -2.0
    call.step_batch(X, BUF, OUT, st, alive)
    assert (st <= native.STATUS_MODIFIED).all()
    with pytest.raises(ds.InvalidInputError, match="C-contiguous"):
        call.step_batch(np.asfortranarray(np.zeros((n, 3))), BUF, OUT, st, alive)
    with pytest.raises(ds.InvalidInputError, match="int32"):
        call.step_batch(X, BUF, OUT, st.astype(np.int64), alive)
    with pytest.raises(ds.InvalidInputError, match=r"shape \(4,\)"):
        call.h_batch(X, np.zeros(3))
    with pytest.raises(ds.NativeLibraryError, match="vector=True"):  # not a vector build
        call.predict_batch(X, BUF, np.zeros((n, 3)))
    with pytest.raises(ds.InvalidInputError, match="input buffer"):
        call.step(X[0], np.zeros(5))
    import copy
    import pickle

    for clone in (copy.copy, copy.deepcopy, pickle.dumps):  # would share the capsule
        with pytest.raises(TypeError, match="native memory"):
            clone(call)
    assert pickle.loads(pickle.dumps(ctrl)).compiled.capsule != call.capsule


def test_status_codes_are_one_table_for_c_and_python(unicycle_barrier):
    header = status.c_header()
    for code in status.Status:
        assert f"DS_{code.name} " in header and f"= {int(code)}," in header
    assert [int(s) for s in status.Status] == list(range(len(status.Status)))
    assert native.STATUS_INFEASIBLE == status.Status.INFEASIBLE == 3
    spec = ds.Shield(unicycle_barrier).filter_spec()
    sources = native.generate_sources(spec)
    assert sources["ds_status.h"] == header
    assert f"status={status.table_hash()}" in native.signature_text(spec, "k")
    assert status.describe(8).startswith("NO_SLOT (") and status.describe(99) == (
        "unknown status 99")


def test_sanitizer_flags_enter_the_build_and_the_signature(monkeypatch, unicycle_barrier):
    monkeypatch.delenv(build.SANITIZE_ENV, raising=False)
    spec = ds.Shield(unicycle_barrier).filter_spec()
    plain = native.compile_flags()
    assert "sanitize=none" in native.signature_text(spec, "k")
    monkeypatch.setenv(build.SANITIZE_ENV, "undefined,address")
    assert native.sanitizers() == ("address", "undefined")
    flags = native.compile_flags()
    assert "-fsanitize=address,undefined" in flags and "-fno-sanitize-recover=undefined" in flags
    assert "-O0" in flags and "-O2" not in flags and "-O2" in plain
    assert "sanitize=address,undefined" in native.signature_text(spec, "k")
    assert "sanitize=none" in native.signature_text(spec, "k", sanitize=())
    monkeypatch.setenv(build.SANITIZE_ENV, "thread")
    with pytest.raises(ds.NativeLibraryError, match="thread"):
        native.sanitizers()


@needs_cc
def test_batched_calls_run_in_threads_at_once(unicycle_barrier):
    """ds_filter_batch releases the interpreter lock: compiled filters of one library in
    four threads at once give each the answers it gives alone."""
    import threading

    filters = [ds.Shield(unicycle_barrier, on_infeasible="best_effort").compile()
               for _ in range(4)]
    rng = np.random.default_rng(0)
    rows = [(np.column_stack([rng.uniform(-2, 2, (300, 2)), rng.uniform(-3, 3, 300)]),
             rng.uniform(-20, 20, (300, 1))) for _ in filters]
    alone = [f.filter_batch(s, u) for f, (s, u) in zip(filters, rows, strict=True)]
    together = [None] * 4

    def worker(k):
        for _ in range(5):
            together[k] = filters[k].filter_batch(*rows[k])

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for a, b in zip(alone, together, strict=True):
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.psi_values, b.psi_values)
