"""The fast stage as one native call, and exported as C: one recorded run, equal arrays.

A run of the Python fast stage is recorded (:class:`~delayshield.runtime.trace.
TraceRecorder`) and replayed through the Python stage, the native stage
(:class:`~delayshield.runtime.native_stage.NativeFastStage`, one C call per instant), the
native real-time loop on its stepped clock, and the exported C fast stage compiled
standalone with ``cc`` and driven by ``examples/fast_stage/replay.c``: every release and
every commit equal, bit for bit. Virtual clock throughout.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from delayshield import SafeController, Shield
from delayshield.errors import InvalidInputError, ShieldInfeasible
from delayshield.native import find_compiler, sanitizers
from delayshield.native.fast_layout import (
    PROPOSAL_SOURCES,
    RECORD,
    RELEASE,
    RELEASE_SOURCES,
    layout,
)
from delayshield.runtime import (
    FastStage,
    Fixed,
    LogNormal,
    Overrunning,
    Runtime,
    RuntimeConfig,
    SimulatedPlant,
    VirtualClock,
)
from delayshield.runtime.native_loop import NativeLoop, replay_loop
from delayshield.runtime.native_stage import NativeFastStage, native_stage_problem
from delayshield.runtime.trace import ReplayResult, TraceRecorder, replay
from delayshield.systems import unicycle

# the recorded runs are degraded on purpose (overruns, held proposals): the warning is known
pytestmark = pytest.mark.filterwarnings("ignore::delayshield.errors.DegradedRunWarning")
T = 0.05
ROOT = Path(__file__).resolve().parent.parent
REPLAY_C = ROOT / "examples" / "fast_stage" / "replay.c"




def recorded_run(system, barrier, config, steps=160, **kw):
    """A run on the Python fast stage, its telemetry and its trace."""
    rt = Runtime(system, barrier, kw.pop("nominal", unicycle.nominal), config, **kw)
    assert rt.fast_backend == "python"
    rec = TraceRecorder()
    try:
        tel = rt.run(SimulatedPlant(system, unicycle.X0), steps, trace=rec)
    except ShieldInfeasible as exc:
        tel = exc.telemetry
    return rt, tel, rec.trace()


def assert_equal(result: ReplayResult, tel, what):
    assert result.differences(tel) == [], what


def c_replay(folder: Path, trace) -> ReplayResult:
    """Build replay.c against the exported sources in ``folder`` and run ``trace``."""
    cc = find_compiler()
    c_files = sorted(p.name for p in folder.glob("*.c"))
    san = sanitizers()  # the sanitizer run builds the exported code sanitized too
    flags = [f"-fsanitize={','.join(san)}", "-fno-omit-frame-pointer", "-g",
             "-fno-sanitize-recover=all"] if san else []
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Werror", "-DDS_NO_MALLOC", *flags, "-I.",
                    "-o", "replay", str(REPLAY_C), *c_files, "-lm"], cwd=folder, check=True)
    out = subprocess.run(["./replay"], cwd=folder, input=trace.to_text(), text=True,
                         capture_output=True, check=True).stdout.splitlines()
    n_x, n_u = trace.states.shape[1], trace.initial_inputs.shape[1]
    rel, rec = layout(RELEASE, n_x, n_u), layout(RECORD, n_x, n_u, start=sum(
        sl.stop - sl.start for sl in layout(RELEASE, n_x, n_u).values()))
    rows = np.array([[float.fromhex(v) for v in line.split()] for line in out
                     if not line.startswith("status")])
    return ReplayResult(
        applied=rows[:, rel["u"]], applied_source=np.array(
            [RELEASE_SOURCES[int(v)] for v in rows[:, rel["source"].start]], dtype=str),
        applied_certified=rows[:, rel["certified"].start] != 0,
        x_predicted=rows[:, rec["x_predicted"]], u_nominal=rows[:, rec["u_nominal"]],
        u_committed=rows[:, rec["u"]], proposal_source=np.array(
            [PROPOSAL_SOURCES[int(v)] for v in rows[:, rec["source"].start]], dtype=str),
        proposal_age=rows[:, rec["age"].start].astype(np.int64),
        shield_active=rows[:, rec["modified"].start] != 0,
        certified=rows[:, rec["certified"].start] != 0, psi=rows[:, rec["psi"].start],
        fast_overrun=rows[:, rec["accepted"].start] == 0,
        commit_time=rows[:, rec["at"].start], chain=rows[:, rec["chain"].start].astype(int))


# -------------------------------------------------------------- one run, every fast stage

@pytest.mark.parametrize("case", ["held_plans_overruns", "backup_policy_jitter"])
def test_one_recorded_run_replays_equal_through_every_fast_stage(
        tmp_path, unicycle_system, unicycle_barrier, unicycle_symbolic_nominal,
        unicycle_planner, case):
    if case == "held_plans_overruns":  # no backup policy: the last proposal is held
        cfg = RuntimeConfig(period=T, executor="simulated", nominal_delay=3, backup_chain=2,
                            nominal_compute_time=Fixed(0.14), seed=3, fast_stage="python",
                            fast_compute_time=Overrunning(Fixed(1e-4), 0.15, Fixed(0.06)))
        kw = {"nominal": unicycle_planner}
    else:
        cfg = RuntimeConfig(period=T, executor="simulated", nominal_delay=2, workers=2,
                            backup_chain=1, nominal_compute_time=LogNormal(0.06, 0.6), seed=8,
                            fast_compute_time=Overrunning(Fixed(1e-4), 0.1, Fixed(0.06)),
                            fast_stage="python")
        kw = {"fallback": unicycle_symbolic_nominal}
    rt, tel, trace = recorded_run(unicycle_system, unicycle_barrier, cfg, **kw)
    assert tel.fast_overrun.sum() > 5 and (tel.applied_source == "backup").sum() > 0
    assert tel.shield_active.sum() > 10
    common = dict(period=T, shield_delay=cfg.tau_s, backup_chain=cfg.backup_chain,
                  fallback=kw.get("fallback"), clock=VirtualClock(), compute_time=Fixed(0.0))
    compiled = rt.compiled
    assert compiled is not None
    assert_equal(replay(FastStage(unicycle_system, compiled, **common), trace), tel, "python")
    assert_equal(replay(NativeFastStage(unicycle_system, compiled, **common), trace), tel,
                 "native")
    looped = NativeFastStage(unicycle_system, compiled, loop=True, **common)
    with NativeLoop(looped, steps=trace.steps, stepped=True) as loop:
        assert_equal(replay_loop(loop, trace), tel, "native loop")
    if case == "backup_policy_jitter" and find_compiler() is not None:  # the policy in C too
        folder = tmp_path / "exported"
        rt.export_c(folder)
        assert_equal(c_replay(folder, trace), tel, "exported C")


def test_runtime_picks_the_native_stage_and_it_matches_python(
        unicycle_system, unicycle_barrier, unicycle_symbolic_nominal):
    cfg = RuntimeConfig(period=T, executor="simulated", nominal_delay=2, backup_chain=2,
                        nominal_compute_time=LogNormal(0.07, 0.5), seed=1,
                        fast_compute_time=Fixed(1e-4))
    runs = {}
    for fast in ("native", "python"):
        c = RuntimeConfig(**{**cfg.__dict__, "fast_stage": fast})
        rt = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, c,
                     fallback=unicycle_symbolic_nominal)
        assert rt.fast_backend == fast
        runs[fast] = rt.run(SimulatedPlant(unicycle_system, unicycle.X0), 200)
    for name in (*ReplayResult.TELEMETRY_FIELDS, "states", "nominal_finished",
                 "nominal_status"):
        np.testing.assert_array_equal(getattr(runs["native"], name),
                                      getattr(runs["python"], name), err_msg=name)
    auto = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, cfg)
    assert auto.fast_backend == "native"  # no fallback: nothing to trace
    with_python_fallback = Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, cfg,
                                   fallback=unicycle.nominal)
    assert with_python_fallback.fast_backend == "python"


def test_native_step2_in_c_equals_python(unicycle_system, unicycle_barrier,
                                         unicycle_symbolic_nominal):
    kw = dict(period=T, shield_delay=3, backup_chain=2, fallback=unicycle_symbolic_nominal,
              clock=VirtualClock(), compute_time=Fixed(0.0))
    stage = NativeFastStage(unicycle_system, Shield(unicycle_barrier), **kw)
    ref = FastStage(unicycle_system, stage.compiled, **kw)
    init = ref.reset(unicycle.X0)
    stage.init_native(unicycle.X0)
    stage.start(0.0)
    ref.start(0.0)
    for k in range(5):  # slots 0-2 Step 2's, 3-4 its backups (no proposals, no commits)
        a, b = stage.release(k), ref.release(k)
        assert (a.source, a.certified) == (b.source, b.certified)
        np.testing.assert_array_equal(a.u, b.u)
        if k < 3:
            np.testing.assert_array_equal(a.u, init.inputs[k])
    with pytest.raises(InvalidInputError, match="NOT_IN_SAFE_SET"):
        stage.init_native([0.5, 0.0, 0.0])


def test_what_cannot_run_natively(unicycle_system, unicycle_barrier):
    shield = Shield(unicycle_barrier)
    assert native_stage_problem(shield, None, unicycle_system) is None
    assert "not symbolic" in native_stage_problem(shield, unicycle.nominal, unicycle_system)
    assert native_stage_problem(shield, unicycle.nominal, unicycle_system, trace=True) is None
    cfg = RuntimeConfig(period=T, executor="simulated", fast_stage="native")
    with pytest.raises(InvalidInputError, match="not possible"):
        Runtime(unicycle_system, unicycle_barrier, unicycle.nominal, cfg, backend="python")


def test_controller_exports_its_paper_fast_stage(tmp_path, unicycle_system, unicycle_barrier):
    ctrl = SafeController(unicycle_system, unicycle_barrier, unicycle.nominal, delay=2,
                          trace_nominal=True, backend="python")  # exporting needs no build
    names = {p.name for p in ctrl.export_c(tmp_path / "c", fast_stage=True)}
    assert {"ds_fast_stage.h", "ds_fast.c", "ds_fast_config.h"} <= names
    config = (tmp_path / "c" / "ds_fast_config.h").read_text()
    assert "#define DS_FAST_TAU 2" in config and "#define DS_FAST_BACKUPS 0" in config
    with pytest.raises(InvalidInputError, match="compensated"):
        SafeController(unicycle_system, unicycle_barrier, unicycle.nominal, delay=1,
                       mode="uncompensated").export_c(tmp_path / "u", fast_stage=True)
