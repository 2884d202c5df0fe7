"""Latency of the shielded controller step against per-step optimisation baselines.

Run: python bench/latency.py [--steps N] [--baseline-steps M]

For each case it prints median and p99 of ``SafeController.step`` over the steps of
closed-loop runs (Python backend and the default ``auto`` backend, which is the compiled one
when a C compiler is present), the raw native call (``ds_step`` through ctypes with
preallocated buffers), and two baselines solving eq. 21 on the *same* predicted states and
nominal inputs:

(a) ``scipy.optimize.minimize(method="SLSQP")`` with CasADi gradients, started at u_H;
(b) a CasADi IPOPT solve per step (problem built once, parameterised by x and u_H), which is
    what existing discrete-time CBF codes do.

It also prints ours/baseline ratios and each method's failure count (returned input not
permissive: psi_r < -1e-9, our certification tolerance; in brackets the gross failures with
psi_r < -1e-6) on the states where a permissive input exists. Figures are printed, never
asserted.

Cases: unicycle pass-through, unicycle shield active, bicycle with 3 obstacles and bounds.
"""

from __future__ import annotations

import argparse
import ctypes
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.optimize import minimize

import delayshield as ds
from delayshield._fast import FastFunction
from delayshield.systems import bicycle, unicycle


@dataclass
class Samples:
    times: list[float] = field(default_factory=list)
    failures: int = 0
    gross_failures: int = 0

    def add(self, seconds: float, ok: bool = True, gross: bool = False) -> None:
        self.times.append(seconds)
        self.failures += not ok
        self.gross_failures += gross

    def stats(self) -> tuple[int, float, float]:
        us = np.asarray(self.times) * 1e6
        if us.size == 0:
            return 0, float("nan"), float("nan")
        return int(us.size), float(np.median(us)), float(np.percentile(us, 99))


@dataclass
class Record:
    """A closed-loop step: measured state, buffer, predicted state, nominal input, modified."""

    x: np.ndarray
    buf: np.ndarray
    xhat: np.ndarray
    uh: np.ndarray
    modified: bool


def closed_loop(
    scenario_system: ds.DiscreteSystem,
    barriers: tuple[ds.HighOrderCBF, ...],
    nominal,
    x0s: list[np.ndarray],
    tau: int,
    steps: int,
    backend: str,
    budget: int,
    trace_nominal: bool,
) -> tuple[dict[str, Samples], list[Record]]:
    """Run closed loops, time every controller step, split pass-through/active."""
    out = {"pass": Samples(), "active": Samples()}
    records: list[Record] = []
    for x0 in x0s:
        ctrl = ds.SafeController(scenario_system, barriers, nominal, delay=tau, backend=backend,
                                 trace_nominal=trace_nominal)
        try:
            initial = ctrl.reset(x0)
        except ds.DelayShieldError:
            continue
        pending = list(initial)
        x = np.array(x0, dtype=float)
        for _ in range(steps):
            buf = ctrl.predictor.matrix.copy()
            t0 = time.perf_counter()
            try:
                step = ctrl.step(x)
            except ds.ShieldInfeasible:
                break
            dt = time.perf_counter() - t0
            out["active" if step.modified else "pass"].add(dt, step.certified)
            records.append(Record(x.copy(), buf, step.x_predicted.copy(), step.u_nominal.copy(),
                                  step.modified))
            pending.append(step.u)
            x = scenario_system.step(x, pending.pop(0))
        if len(records) >= budget:
            break
    return out, records


class Baselines:
    """SLSQP and IPOPT solves of eq. 21 (all barriers, box bounds) at given (xhat, u_H)."""

    def __init__(self, shield: ds.Shield) -> None:
        system = shield.system
        x, u = system.x_sym, system.u_sym
        g = shield.constraints(x, u)
        self.n_u = system.n_u
        self.g = FastFunction(shield.constraints)
        self.jac = FastFunction(ca.Function("dpsi_du", [x, u], [ca.densify(ca.jacobian(g, u))]))
        self.lb, self.ub = system.lower_bounds, system.upper_bounds
        p = ca.SX.sym("p", system.n_x + system.n_u)
        nlp = {"x": u, "p": p, "f": ca.sumsqr(u - p[system.n_x:]),
               "g": shield.constraints(p[: system.n_x], u)}
        self.ipopt = ca.nlpsol("baseline", "ipopt", nlp, {
            "print_time": False, "error_on_fail": False,
            "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-8}})
        self.m = len(shield.barriers)

    def permissive(self, xhat: np.ndarray, u: np.ndarray, tol: float = 1e-9) -> bool:
        inside = bool(np.all(u >= self.lb - 1e-12) and np.all(u <= self.ub + 1e-12))
        return inside and bool(np.all(self.g(xhat, u)[0] >= -tol))

    def slsqp(self, xhat: np.ndarray, uh: np.ndarray) -> np.ndarray:
        bounds = [(None if not np.isfinite(lo) else lo, None if not np.isfinite(hi) else hi)
                  for lo, hi in zip(self.lb, self.ub, strict=True)]
        res = minimize(
            lambda u: float(np.sum((u - uh) ** 2)), np.clip(uh, self.lb, self.ub),
            jac=lambda u: 2 * (u - uh), method="SLSQP", bounds=bounds,
            constraints=[{"type": "ineq", "fun": lambda u: self.g(xhat, u)[0].copy(),
                          "jac": lambda u: self._jac_rows(xhat, u)}],
            options={"maxiter": 100, "ftol": 1e-12},
        )
        return np.asarray(res.x, dtype=float)

    def _jac_rows(self, xhat: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.jac(xhat, u)[0].reshape(self.n_u, self.m).T.copy()

    def ipopt_solve(self, xhat: np.ndarray, uh: np.ndarray) -> np.ndarray:
        sol = self.ipopt(x0=np.clip(uh, self.lb, self.ub), p=np.concatenate([xhat, uh]),
                         lbx=self.lb, ubx=self.ub, lbg=0.0, ubg=np.inf)
        return np.asarray(sol["x"], dtype=float).reshape(-1)


def time_baselines(base: Baselines, records: list[Record], shield: ds.Shield, limit: int):
    out = {"slsqp": Samples(), "ipopt": Samples()}
    for rec in records[:limit]:
        # only count failures where a permissive input exists (our exact answer certifies it)
        exists = shield.filter(rec.xhat, rec.uh).certified
        for name, fn in (("slsqp", base.slsqp), ("ipopt", base.ipopt_solve)):
            t0 = time.perf_counter()
            u = fn(rec.xhat, rec.uh)
            dt = time.perf_counter() - t0
            out[name].add(dt, (not exists) or base.permissive(rec.xhat, u),
                          exists and not base.permissive(rec.xhat, u, tol=1e-6))
    return out


def time_native(ctrl: ds.SafeController, records: list[Record]) -> Samples:
    """The raw ds_step call through ctypes with preallocated buffers (one native call)."""
    native = ctrl.compiled
    samples = Samples()
    if native is None or not native.has_nominal:
        return samples
    fn = native.cstep
    x = np.zeros(ctrl.system.n_x)
    buf = np.zeros_like(ctrl.predictor.matrix)
    out = np.zeros_like(native.out_step)
    px, pb, po = (ctypes.c_void_p(a.ctypes.data) for a in (x, buf, out))
    clock = time.perf_counter_ns
    for rec in records:
        x[:] = rec.x
        buf[...] = rec.buf
        t0 = clock()
        status = fn(native.capsule, px, pb, po)
        dt = clock() - t0
        samples.add(dt * 1e-9, status <= 1)
    return samples


def line(name: str, s: Samples, ref: Samples | None = None) -> str:
    n, med, p99 = s.stats()
    text = (f"  {name:<36} n={n:6d}  median={med:10.2f} us  p99={p99:10.2f} us  "
            f"failures={s.failures} (psi<-1e-6: {s.gross_failures})")
    if ref is not None and ref.times:
        text += f"  ratio ours/this={np.median(ref.times) / np.median(s.times):.4f}"
    return text


def unicycle_states(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.array([rng.uniform(-6.0, -3.0), rng.uniform(-0.8, 0.8), rng.uniform(-0.5, 0.5)])
            for _ in range(n)]


def bicycle_states(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.array([rng.uniform(-7.0, -5.0), rng.uniform(-1.0, 1.0), rng.uniform(-0.3, 0.3),
                      rng.uniform(0.5, 1.5)]) for _ in range(n)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=12000,
                        help="controller steps to time per case (at least; default 12000)")
    parser.add_argument("--baseline-steps", type=int, default=10000,
                        help="states on which the baselines are timed per case (default 10000)")
    args = parser.parse_args()
    print(f"compiler: {ds.native.find_compiler()}")

    # ---------------------------------------------------------------- unicycle
    system = unicycle.make_system()
    barrier = unicycle.make_barrier(system)
    shield = ds.Shield(barrier)
    base = Baselines(shield)
    # enough runs for the requested number of *active* steps (about 56 per 600-step run)
    n_runs = max(4, int(np.ceil(args.steps / 50)))
    x0s = unicycle_states(n_runs, seed=1)
    results = {}
    for backend in ("python", "auto"):
        results[backend], records = closed_loop(system, (barrier,), unicycle.nominal, x0s, 1, 600,
                                                backend, budget=10**9, trace_nominal=True)
    ctrl = ds.SafeController(system, barrier, unicycle.nominal, delay=1, trace_nominal=True)
    for case, active in (("unicycle pass-through", False), ("unicycle shield active", True)):
        recs = [r for r in records if r.modified == active]
        print(f"\n{case} (tau = 1, {len(recs)} steps from {len(x0s)} closed-loop runs)")
        ours_py = results["python"]["active" if active else "pass"]
        ours_auto = results["auto"]["active" if active else "pass"]
        native = time_native(ctrl, recs)
        bl = time_baselines(base, recs, shield, args.baseline_steps)
        print(line("SafeController.step, python", ours_py))
        print(line(f"SafeController.step, auto ({ctrl.backend})", ours_auto))
        print(line("native ds_step via ctypes", native))
        for name, label in (("slsqp", "baseline (a) scipy SLSQP"),
                            ("ipopt", "baseline (b) CasADi IPOPT")):
            print(line(label, bl[name]))
            for ours_name, ours in (("python", ours_py), ("auto", ours_auto),
                                    ("native", native)):
                if ours.times and bl[name].times:
                    print(f"      ratio ours({ours_name})/{name} = "
                          f"{np.median(ours.times) / np.median(bl[name].times):.4f}"
                          f"  (speed-up {np.median(bl[name].times) / np.median(ours.times):.0f}x)")

    # ---------------------------------------------------------------- bicycle
    sc = bicycle.make_scenario()
    b_shield = ds.Shield(sc.barriers)
    b_base = Baselines(b_shield)
    n_runs = max(4, int(np.ceil(args.steps / 300)))
    x0s = bicycle_states(n_runs, seed=2)
    print(f"\nbicycle, 3 obstacles, input bounds (tau = 2, {n_runs} closed-loop runs of 300 steps)")
    b_results = {}
    for backend in ("python", "auto"):
        b_results[backend], b_records = closed_loop(sc.system, sc.barriers, sc.nominal, x0s, 2,
                                                    300, backend, budget=10**9, trace_nominal=True)
    bl = time_baselines(b_base, b_records, b_shield, args.baseline_steps)
    for backend in ("python", "auto"):
        for part in ("pass", "active"):
            print(line(f"SafeController.step, {backend}, {part}", b_results[backend][part]))
    all_py = Samples(b_results["python"]["pass"].times + b_results["python"]["active"].times,
                     b_results["python"]["pass"].failures + b_results["python"]["active"].failures)
    all_auto = Samples(b_results["auto"]["pass"].times + b_results["auto"]["active"].times,
                       b_results["auto"]["pass"].failures + b_results["auto"]["active"].failures)
    print(line("SafeController.step, python, all", all_py))
    print(line("SafeController.step, auto, all", all_auto))
    for name, label in (("slsqp", "baseline (a) scipy SLSQP"), ("ipopt", "baseline (b) IPOPT")):
        print(line(label, bl[name]))
        print(f"      ratio ours(auto, all)/{name} = "
              f"{np.median(all_auto.times) / np.median(bl[name].times):.4f}")


if __name__ == "__main__":
    main()
