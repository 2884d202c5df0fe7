"""The ROS 2 demo: a simulated robot, the scenario's MPC and the shield node on loopback.

:func:`run_demo` starts the three nodes as three processes (``python -m delayshield.ros2
robot|nominal|shield``) on the local host only (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``,
a ROS domain of its own), lets the shield run for the given duration, stops the others
(SIGTERM: each shuts its executor down and writes its record), and turns the three records
into a :class:`~delayshield.runtime.Telemetry` on the robot's *true* states, a
``summary.json`` (the fields of ``delayshield realtime`` plus the messages received and
dropped per topic and the state age at the instants) and the timeline figure.

This module does not import ROS (the children do), so the command can report a missing
extra cleanly.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._fast import FastFunction
from .._tracing import as_nonnegative_int
from ..barrier import min_h_function
from ..errors import DemoProcessError, InvalidInputError
from ..runtime.telemetry import Telemetry
from ._rclpy import require_rclpy

__all__ = ["DemoConfig", "assemble", "run_demo"]


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """Settings of :func:`run_demo`.

    Parameters
    ----------
    scenario : str
        A shipped scenario name, ``MODULE:FUNCTION`` or ``FILE.py:FUNCTION``.
    duration : float
        Seconds of shield instants (``duration / T`` instants).
    period : float, optional
        ``T`` (default: the scenario's).
    shield_delay, backup_chain : int
        The shield node's ``tau_s`` and backup chain.
    mismatch : float
        The robot's plant-parameter factor (1: the model itself).
    nominal : {"mpc", "paper"}
        The planner: the scenario's MPC (whole plans) or its nominal law.
    horizon : int
        MPC steps.
    state_map, input_map : str, optional
        Declared maps (``"position.x,position.y,orientation.yaw"``, ``"angular.z"``): the
        state as ``nav_msgs/Odometry`` and the commands as ``geometry_msgs/TwistStamped``;
        default: stamped ``Float64MultiArray`` messages.
    domain_id : int, optional
        ``ROS_DOMAIN_ID`` of the run (default: one drawn at random in 1..100).
    startup_timeout : float
        Seconds the nodes may take to start (import, compile the shield from the cache).
    """

    scenario: str
    duration: float = 10.0
    period: float | None = None
    shield_delay: int = 1
    backup_chain: int = 1
    mismatch: float = 1.0
    nominal: str = "mpc"
    horizon: int = 30
    state_map: str | None = None
    input_map: str | None = None
    domain_id: int | None = None
    startup_timeout: float = 120.0

    def __post_init__(self) -> None:
        for name in ("duration", "startup_timeout"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0):
                raise InvalidInputError(f"{name} must be a positive number of seconds, got "
                                        f"{v!r}")
        if self.period is not None and not (math.isfinite(self.period) and self.period > 0):
            raise InvalidInputError(f"period must be positive, got {self.period!r}")
        as_nonnegative_int(self.shield_delay, "shield_delay", allow_zero=False)
        as_nonnegative_int(self.backup_chain, "backup_chain")
        as_nonnegative_int(self.horizon, "horizon", allow_zero=False)
        if self.nominal not in ("mpc", "paper"):
            raise InvalidInputError(f"nominal must be mpc or paper, got {self.nominal!r}")
        if not (math.isfinite(self.mismatch) and self.mismatch > 0):
            raise InvalidInputError(f"mismatch must be a positive factor, got {self.mismatch!r}")
        if self.domain_id is not None and not 0 <= int(self.domain_id) <= 101:
            raise InvalidInputError(f"domain_id must be in 0..101, got {self.domain_id!r}")


def _ros_args(params: dict[str, Any]) -> list[str]:
    out = ["--ros-args"]
    for name, value in params.items():
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, float):
            text = repr(float(value))
        else:
            text = str(value)
        out += ["-p", f"{name}:={text}"]
    return out


def _terminate(proc: subprocess.Popen[bytes], grace: float) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run_demo(config: DemoConfig, out: str | Path) -> dict[str, Any]:
    """Run the three nodes, write the records, ``summary.json``, the telemetry and
    ``timeline.png`` to ``out``; return the summary.

    Raises
    ------
    MissingExtraError
        rclpy or a message package is not installed (extra ``ros2``).
    DemoProcessError
        A node exited with an error or the shield did not finish in time (the logs are in
        ``out/logs``).
    """
    require_rclpy()
    from ..systems import resolve_scenario

    out = Path(out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    factory = resolve_scenario(config.scenario)  # fails here, before any process starts
    scenario = factory(T=config.period) if config.period is not None else factory()
    period = float(config.period or scenario.T or 0.05)
    if config.nominal == "mpc" and scenario.make_mpc is None:
        raise InvalidInputError(f"the scenario {config.scenario} has no MPC "
                                "(Scenario.make_mpc is None); use the nominal 'paper'")
    domain = config.domain_id if config.domain_id is not None else random.randint(1, 100)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
    state = ({"state_interface": "odometry", "state_map": config.state_map}
             if config.state_map else {"state_interface": "array"})
    command = ({"command_interface": "twist_stamped", "input_map": config.input_map}
               if config.input_map else {"command_interface": "array"})
    records = {role: out / f"{role}.json" for role in ("robot", "nominal", "shield")}
    for path in records.values():
        path.unlink(missing_ok=True)
    common = {"scenario": config.scenario, "period": period}
    params = {
        "robot": {**common, "mismatch": float(config.mismatch), **state, **command,
                  "record_path": str(records["robot"])},
        "nominal": {**common, "nominal": config.nominal, "horizon": int(config.horizon),
                    "record_path": str(records["nominal"])},
        "shield": {**common, "shield_delay": int(config.shield_delay),
                   "backup_chain": int(config.backup_chain), **state, **command,
                   "proposal_interface": "array", "record_path": str(records["shield"])},
    }
    timeout = config.duration + config.startup_timeout
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs = {role: (out / "logs" / f"{role}.log").open("wb") for role in params}
    started = time.monotonic()
    try:
        for role in ("robot", "nominal", "shield"):
            duration = (["--duration", repr(float(config.duration))] if role == "shield"
                        else [])
            procs[role] = subprocess.Popen(
                [sys.executable, "-m", "delayshield.ros2", role, "--timeout",
                 repr(float(timeout)), *duration, *_ros_args(params[role])],
                env=env, stdout=logs[role], stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            code = procs["shield"].wait(timeout=timeout + 30.0)
        except subprocess.TimeoutExpired as exc:
            raise DemoProcessError(f"the shield node did not finish within {timeout:g} s; "
                                   f"see {out / 'logs'}") from exc
        if code != 0:
            raise DemoProcessError(f"the shield node exited with code {code}; see "
                                   f"{out / 'logs' / 'shield.log'}")
    finally:
        for role in ("nominal", "robot", "shield"):
            if role in procs:
                _terminate(procs[role], grace=20.0)
        for fh in logs.values():
            fh.close()
    wall = time.monotonic() - started
    for role, path in records.items():
        if not path.is_file():
            raise DemoProcessError(f"the {role} node wrote no record (exit code "
                                   f"{procs[role].returncode}); see "
                                   f"{out / 'logs' / (role + '.log')}")
    loaded: dict[str, dict[str, Any]] = {role: json.loads(path.read_text())
                                         for role, path in records.items()}
    tel, extra = assemble(scenario, loaded["shield"], loaded["robot"], loaded["nominal"])
    summary = tel.summary()
    summary.update(extra)
    summary.update(scenario=config.scenario, config=asdict(config), domain_id=domain,
                   wall_time=wall, executor="ros2", clock="real")
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    tel.to_json(out / "telemetry.json")
    tel.to_csv(out / "telemetry.csv")
    from ..plotting import plot_timeline

    plot_timeline(tel, out / "timeline.png",
                  title=f"{config.scenario} over ROS 2 ({config.nominal} nominal node, robot "
                        f"node, shield node): tau_s = {tel.tau_s}, T = {period:g} s")
    return summary


def assemble(scenario: Any, shield: dict[str, Any], robot: dict[str, Any],
             nominal: dict[str, Any]) -> tuple[Telemetry, dict[str, Any]]:
    """The three nodes' records as a :class:`Telemetry` on the robot's true states, and the
    ROS fields of the summary (messages per topic, state ages, tick statuses)."""
    T = float(shield["period"])
    tau_s = int(shield["tau_s"])
    t0_ns = int(shield["epoch_ns"]) + round(float(shield["t0"] or 0.0) * 1e9)
    true = {int(r["slot"]): np.asarray(r["state"], dtype=float) for r in robot["rows"]}
    if robot.get("final_slot") is not None:
        true.setdefault(int(robot["final_slot"]), np.asarray(robot["final_state"], float))
    ticks = [t for t in shield["ticks"]]
    n = 0
    while n < len(ticks) and int(ticks[n]["instant"]) in true and (
            int(ticks[n]["instant"]) + 1 in true):
        n += 1
    ticks = ticks[:n]
    system = scenario.system
    n_x, n_u = system.n_x, system.n_u
    nan_x, nan_u = np.full(n_x, np.nan), np.full(n_u, np.nan)
    instants = np.array([int(t["instant"]) for t in ticks], dtype=np.int64)
    states = np.array([true[int(k)] for k in instants] + (
        [true[int(instants[-1]) + 1]] if n else []), dtype=float).reshape(-1, n_x)
    if not n:
        states = np.asarray(scenario.x0, dtype=float).reshape(1, n_x)
    h_fn = FastFunction(min_h_function(scenario.barriers))
    h = np.array([float(h_fn(s)[0][0]) for s in states])
    commits = [t["commit"] for t in ticks]

    def col(key: str, default: Any) -> list[Any]:
        return [default if c is None else c[key] for c in commits]

    x_pred = np.array(col("x_predicted", nan_x), dtype=float).reshape(-1, n_x)
    # the fast stage's own time (release to commit) where it committed, else the tick's
    latency = np.array([t["latency"] if t["commit"] is None else t["commit"]["latency"]
                        for t in ticks], dtype=float)
    duration = np.array([t["latency"] if t["commit"] is None else t["commit"]["duration"]
                         for t in ticks], dtype=float)
    nom_rows = nominal["rows"]
    nom_started = np.array([(r["started_ns"] - t0_ns) * 1e-9 for r in nom_rows], dtype=float)
    nom_finished = np.array([(r["finished_ns"] - t0_ns) * 1e-9 for r in nom_rows], dtype=float)
    nom_slot = np.array([r["slot"] for r in nom_rows], dtype=np.int64)
    commit_time = (nom_slot - tau_s) * T  # when the fast stage of the slot runs
    nom_status = np.array(["failed" if r["error"] else ("on_time" if fin <= ct else "late")
                           for r, fin, ct in zip(nom_rows, nom_finished, commit_time,
                                                 strict=True)], dtype=str)
    tel = Telemetry(
        period=T, tau_s=tau_s, tau_h=1, mode="two_stage", executor="ros2", clock="real",
        backup_chain=int(shield["backup_chain"]), margin=float(shield["margin"]),
        time=(instants * T).astype(np.float64),
        lateness=np.array([t["now"] - t["time"] for t in ticks], dtype=float),
        states=states, h=h,
        applied=np.array([t["release_u"] for t in ticks], dtype=float).reshape(-1, n_u),
        applied_source=np.array([t["release_source"] for t in ticks], dtype=str),
        applied_certified=np.array([t["release_certified"] for t in ticks], dtype=bool),
        target_slot=instants + tau_s, x_predicted=x_pred,
        proposal_source=np.array([t["proposal_source"] if t["commit"] is not None
                                  else t["status"] for t in ticks], dtype=str),
        proposal_age=np.array([t["proposal_age"] for t in ticks], dtype=np.int64),
        u_nominal=np.array(col("u_nominal", nan_u), dtype=float).reshape(-1, n_u),
        u_committed=np.array(col("u", nan_u), dtype=float).reshape(-1, n_u),
        shield_active=np.array(col("shield_active", False), dtype=bool),
        certified=np.array(col("certified", False), dtype=bool),
        psi=np.array(col("psi", np.nan), dtype=float),
        fast_latency=latency, chain_latency=np.array(col("chain_latency", 0.0), dtype=float),
        fast_duration=duration,
        fast_overrun=np.array([t["status"] == "overrun" for t in ticks], dtype=bool),
        nominal_start_instant=np.floor(nom_started / T + 1e-9).astype(np.int64),
        nominal_slot=nom_slot, nominal_started=nom_started, nominal_finished=nom_finished,
        nominal_status=nom_status,
        nominal_errors=tuple(r["error"] for r in nom_rows if r["error"])[:10],
        stop_reason="completed")
    # the prediction the commit of instant k was certified at, against the true state
    errors = [float(np.max(np.abs(np.asarray(c["x_predicted"]) - true[int(c["slot"])])))
              for c in commits if c is not None and int(c["slot"]) in true]
    s, rc, nc = shield["summary"], robot["counts"], nominal["counts"]
    ages = s["state_age"]
    made = [c for c in commits if c is not None]
    # Messages lost: those published while the receiver listened and early enough to
    # arrive before the shield's last instant (from its start to one period before its
    # last instant), matched one by one (states by their stamps, proposals by their slots)
    T_ns = round(T * 1e9)
    last_ns = t0_ns + (int(instants[-1]) if n else 0) * T_ns
    arrivals = shield.get("arrivals", {"state": [], "proposal": []})
    got_states = np.sort(np.asarray(arrivals["state"], dtype=np.int64))
    sent_states = [t for t in robot.get("state_stamps_ns", []) if t0_ns <= t <= last_ns - T_ns]
    lost_states = 0
    for t in sent_states:
        i = int(np.searchsorted(got_states, t - 1000))
        if not (i < got_states.size and abs(int(got_states[i]) - t) <= 1000):
            lost_states += 1
    got_slots = set(int(v) for v in arrivals["proposal"])
    sent_slots = [int(r["slot"]) for r in nom_rows
                  if r["rows"] and t0_ns <= r["finished_ns"] <= last_ns - T_ns]
    lost_proposals = sum(1 for v in sent_slots if v not in got_slots)
    messages = {
        "command": {"published": int(s["instants"]), "received": int(rc["commands_received"]),
                    "dropped": int(rc["commands_dropped"]),
                    "duplicate": int(rc["commands_duplicate"])},
        "state": {"published": int(rc["states_published"]),
                  "received": int(s["states_received"]) + int(s["states_rejected"]),
                  "rejected": int(s["states_rejected"]), "checked": len(sent_states),
                  "dropped": lost_states},
        "proposal": {"published": int(nc["proposals_published"]),
                     "received": int(s["proposals_received"]) + int(s["proposals_rejected"]),
                     "rejected": int(s["proposals_rejected"]),
                     "rows_late": int(s["proposal_rows_late"]), "checked": len(sent_slots),
                     "dropped": lost_proposals},
        # a planner still computing keeps only the latest request (QoS depth 1): the others
        # are skipped by design, not lost
        "plan_state": {"published": sum(1 for c in made if c["accepted"]),
                       "received": int(nc["requests_received"])},
    }
    messages["plan_state"]["skipped"] = max(
        0, messages["plan_state"]["published"] - messages["plan_state"]["received"])
    extra = {
        "uncertified_commits": int(sum(not c["certified"] for c in made)),
        "no_commit_steps": int(n - len(made)),
        "tick_status": s["tick_status"], "missed_releases": int(s["missed_releases"]),
        "state_age": ages, "messages": messages,
        "prediction_error_max": max(errors) if errors else None,
        "instants_recorded": len(shield["ticks"]), "instants_with_true_state": n,
        "shield_errors": shield.get("errors", []), "last_error": shield.get("last_error"),
        "backend": shield.get("backend"), "fast_stage": shield.get("fast_stage"),
    }
    return tel, extra
