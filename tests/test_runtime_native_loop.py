"""The native real-time loop: its rules on the stepped clock, and a short real-clock smoke test.

The stepped mode runs the same C thread and code as the real loop, but waits for
:meth:`~delayshield.runtime.native_loop.NativeLoop.advance` instead of the clock, so the
tests are deterministic. The real-clock test asserts no timing (a loaded machine passes).
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from delayshield import Shield
from delayshield.errors import InvalidInputError, ShieldInfeasible
from delayshield.native import find_compiler
from delayshield.runtime import (
    Fixed,
    LogNormal,
    Overrunning,
    RealClock,
    Runtime,
    RuntimeConfig,
    SimulatedPlant,
    VirtualClock,
)
from delayshield.runtime.native_loop import NativeLoop
from delayshield.runtime.native_stage import NativeFastStage, export_fast_stage
from delayshield.systems import unicycle

# the recorded runs are degraded on purpose (overruns, held proposals): the warning is known
pytestmark = pytest.mark.filterwarnings("ignore::delayshield.errors.DegradedRunWarning")
T = 0.05
COMPARED = ("states", "applied", "applied_source", "applied_certified", "x_predicted",
            "proposal_source", "proposal_age", "u_nominal", "u_committed", "shield_active",
            "certified", "psi", "fast_overrun", "fast_duration", "nominal_start_instant",
            "nominal_slot", "nominal_started", "nominal_finished", "nominal_status")



def stepped_loop(system, barrier, *, steps, backup_chain=1, fallback=None, period=T,
                 x0=unicycle.X0):
    stage = NativeFastStage(system, Shield(barrier), period=period, backup_chain=backup_chain,
                            fallback=fallback, clock=VirtualClock(), loop=True)
    init = stage.reset(x0, nominal=unicycle.nominal)
    loop = NativeLoop(stage, steps=steps, stepped=True)
    loop.load(init)
    return loop


# ------------------------------------------------------------- the runtime, on the loop

@pytest.mark.parametrize("case", ["jitter_overruns_fallback", "infeasible"])
def test_native_loop_on_the_virtual_clock_gives_the_python_drivers_telemetry(
        unicycle_system, unicycle_barrier, unicycle_symbolic_nominal, case):
    system, barrier, x0 = unicycle_system, unicycle_barrier, unicycle.X0
    kw = {}
    if case == "infeasible":
        system = unicycle.make_system(max_turn_rate=1.0)
        barrier = unicycle.make_barrier(system)
        x0 = [-2.0, 0.0, 0.0]
        base = dict(nominal_compute_time=Fixed(0.04), fast_compute_time=Fixed(0.0))
    else:
        base = dict(nominal_delay=3, workers=2, backup_chain=2,
                    nominal_compute_time=LogNormal(0.1, 0.6), seed=4,
                    fast_compute_time=Overrunning(Fixed(1e-4), 0.1, Fixed(0.06)))
        kw["fallback"] = unicycle_symbolic_nominal
    runs = {}
    for loop in ("python", "native"):
        cfg = RuntimeConfig(period=T, executor="simulated", loop=loop, **base)
        rt = Runtime(system, barrier, unicycle.nominal, cfg, **kw)
        assert rt.fast_backend == "native"
        try:
            runs[loop] = rt.run(SimulatedPlant(system, x0), 120)
        except ShieldInfeasible as exc:
            runs[loop] = exc.telemetry
    py, nat = runs["python"], runs["native"]
    assert nat.loop == "native" and py.loop == "python" and nat.stop_reason == py.stop_reason
    for name in COMPARED:
        np.testing.assert_array_equal(getattr(nat, name), getattr(py, name), err_msg=name)
    assert not nat.stale_state.any() and nat.realtime["dropped"] == 0
    if case == "infeasible":
        assert nat.stop_reason == "infeasible" and 0 < nat.steps < 120
    else:
        assert nat.fast_overrun.sum() > 5 and nat.summary()["uncertified_steps"] == 0


def test_native_loop_needs_the_two_stage_native_fast_stage(unicycle_system, unicycle_barrier):
    with pytest.raises(InvalidInputError, match="two-stage"):
        RuntimeConfig(period=T, loop="native", mode="paper")
    cfg = RuntimeConfig(period=T, executor="simulated", loop="native")
    with pytest.raises(InvalidInputError, match=r"not symbolic|trace"):
        Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, cfg,
                fallback=lambda x: np.random.default_rng().normal(size=1))


# ----------------------------------------------------------------- stale states, by hand

def test_a_stale_state_means_no_commit_backups_then_held_flagged(unicycle_system,
                                                                 unicycle_barrier):
    loop = stepped_loop(unicycle_system, unicycle_barrier, steps=8, backup_chain=2)
    with loop:
        loop.start(0.0)
        x = np.array(unicycle.X0)
        loop.write_state(x, 0.0)
        loop.advance(0, 0.0, 0.0)
        loop.offer(2, [0.1], start=0)
        loop.write_state(x, 0.0)  # measured at t0: at t1 it is one period old, still fresh
        loop.advance(1, T, 0.0)
        for k in range(2, 8):  # no new state: older than one period from t2 on
            loop.advance(k, k * T, 0.0)
        recs = loop.read()
        info = loop.info()
    assert [r.stale for r in recs] == [False, False] + [True] * 6
    assert [r.commit is None for r in recs] == [False, False] + [True] * 6
    assert recs[1].commit.source == "fresh" and recs[2].state_age == pytest.approx(2 * T)
    # slot 2 was committed at instant 1; slots 3, 4 its chained backups; then held
    assert [r.release.source for r in recs] == [
        "initial", "committed", "committed", "backup", "backup", "held", "held", "held"]
    assert [r.release.certified for r in recs] == [True] * 5 + [False] * 3
    assert info["stop_reason"] == "completed" and info["instants"] == 8
    assert not info["sched_fifo"]  # stepped: no real-time request


def test_loop_offers_and_commands(unicycle_system, unicycle_barrier,
                                  unicycle_symbolic_nominal):
    loop = stepped_loop(unicycle_system, unicycle_barrier, steps=4,
                               fallback=unicycle_symbolic_nominal)
    with loop:
        assert loop.command() is None
        with pytest.raises(InvalidInputError):
            loop.advance(0, 0.0)  # not started
        loop.start(0.0)
        loop.write_state(unicycle.X0, 0.0)
        assert loop.offer(1, [[0.2], [0.3]], start=0)
        loop.advance(0, 0.0, 0.0)
        (rec,) = loop.read()
        assert loop.command().slot == 0 and rec.commit.source == "fresh"
        with pytest.raises(InvalidInputError):
            loop.advance(2, 2 * T)  # instants run in order
        loop.write_state(unicycle.X0, T)
        loop.advance(1, T, 0.0)
        (rec,) = loop.read()
        assert rec.commit.source == "plan" and rec.commit.u_nominal.tolist() == [0.3]
        loop.write_state(unicycle.X0, 2 * T)
        loop.advance(2, 2 * T, 0.0)
        (rec,) = loop.read()
        assert rec.commit.source == "backup_policy"
        with pytest.raises(InvalidInputError):
            loop.offer(5, [np.nan], start=2)


def test_model_plant_closes_the_loop_inside_the_thread(unicycle_system, unicycle_barrier):
    """The thread simulates the plant with the model: the released inputs drive it, and the
    states it measures are the model's roll-out of those inputs."""
    x0 = np.array([-3.0, 0.0, 0.0])  # heading at the disc
    loop = stepped_loop(unicycle_system, unicycle_barrier, steps=60, x0=x0)
    with loop:
        loop.simulate_plant(x0)
        loop.start(0.0)
        for k in range(60):
            loop.offer(k + 1, [0.0], start=k)  # drive straight at the disc
            loop.advance(k, k * T, 0.0)
        recs = loop.read()
    assert len(recs) == 60 and not any(r.stale for r in recs)
    x = x0
    for r in recs:  # each measured state: the model stepped with the releases before it
        np.testing.assert_array_equal(r.state, x)
        x = unicycle_system.step(x, r.release.u)
    assert all(r.release.certified for r in recs)
    assert any(r.commit.modified for r in recs)  # the shield turned it away


# --------------------------------------------------------------- real clock: smoke only

def test_real_clock_native_loop_smoke(unicycle_system, unicycle_barrier):
    """A short run of the thread on the real clock (no timing asserted)."""
    stage = NativeFastStage(unicycle_system, Shield(unicycle_barrier), period=0.005,
                            backup_chain=3, clock=RealClock(), loop=True)
    loop = NativeLoop(stage, steps=40, realtime=False)
    loop.load(stage.reset(unicycle.X0, nominal=unicycle.nominal))
    loop.simulate_plant(unicycle.X0)
    with loop:
        loop.start()
        recs = []
        deadline = time.monotonic() + 30
        while loop.info()["running"] and time.monotonic() < deadline:
            time.sleep(0.02)
            recs += loop.read()
        recs += loop.read()
        info = loop.info()
    assert info["stop_reason"] == "completed" and len(recs) == 40 + 0 * info["dropped"]
    assert [r.instant for r in recs] == list(range(40))
    for r in recs:  # every release certified, or flagged held
        assert r.release.certified or r.release.source == "held"


@pytest.mark.skipif(os.environ.get("DELAYSHIELD_TSAN") != "1",
                    reason="opt-in: DELAYSHIELD_TSAN=1 (the sanitizer run)")
def test_loop_under_thread_sanitizer(tmp_path, unicycle_system, unicycle_barrier):
    """The loop's thread against a writer and a reader, real clock and stepped, built with
    -fsanitize=thread (tests/sanitizer/loop_tsan.c): no data race is reported."""
    cc = find_compiler()
    if cc is None:
        pytest.skip("no C compiler")
    folder = tmp_path / "loop"
    export_fast_stage(folder, unicycle_system, Shield(unicycle_barrier), backup_chain=2,
                      loop=True)
    source = Path(__file__).resolve().parent / "sanitizer" / "loop_tsan.c"
    c_files = sorted(p.name for p in folder.glob("*.c"))
    subprocess.run([cc, "-std=c99", "-O1", "-g", "-fsanitize=thread", "-Wall", "-Werror", "-I.",
                    "-o", "tsan", str(source), *c_files, "-lm", "-pthread"], cwd=folder,
                   check=True)
    run = subprocess.run(["./tsan"], cwd=folder, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "TSAN_OPTIONS": "halt_on_error=1:exitcode=66"})
    assert run.returncode == 0, run.stderr[-3000:]
    assert "ThreadSanitizer" not in run.stderr
    # every record of the 2 x 400 instants read or counted as dropped (a reader that falls
    # behind on a loaded machine loses records to the full ring: never silently)
    ok, records, dropped, instants = run.stdout.split()
    assert ok == "ok" and int(instants) == 800 and int(records) + int(dropped) == 800
