"""``ShieldNode``: the certified, delay-compensated safety filter between a planner and a robot.

Its timer callback is one sampling instant of the runtime's fast stage
(:class:`~delayshield.ros2.logic.ShieldLogic`); the subscriptions only store what arrives.
See the docs page "ROS 2" for topics, parameters, QoS and what is guaranteed.
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.time import Time
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ..barrier import HighOrderCBF
from ..errors import DelayShieldError, InvalidInputError
from ..native import build_or_fall_back
from ..shield import CompiledFilter, Shield
from ..system import DiscreteSystem
from .codec import (
    ODOMETRY_FIELDS,
    TWIST_FIELDS,
    decode_stamped_array,
    encode_stamped_array,
    fill_twist,
    input_from_twist,
    parse_fields,
    state_from_odometry,
)
from .logic import ShieldLogic, ShieldSettings, Tick

__all__ = ["COMMAND_INTERFACES", "PARAMETERS", "STATE_INTERFACES", "ShieldNode",
           "parse_constants"]

STATE_INTERFACES: tuple[str, ...] = ("array", "odometry")
"""The message types of the measured state, a stamped ``Float64MultiArray`` (``data[0]`` the
measurement time, seconds on the ROS clock) or a ``nav_msgs/Odometry`` (``state_map``)."""
COMMAND_INTERFACES: tuple[str, ...] = ("array", "twist_stamped", "twist")
"""The message types of proposals and commands, a slot-stamped ``Float64MultiArray``, a
``geometry_msgs/TwistStamped`` or a ``geometry_msgs/Twist`` (``input_map``)."""
_MESSAGE: dict[str, Any] = {"array": Float64MultiArray, "twist_stamped": TwistStamped,
                            "twist": Twist, "odometry": Odometry}


def _choice(params: dict[str, Any], name: str, allowed: tuple[str, ...]) -> str:
    value = str(params[name])
    if value not in allowed:
        raise InvalidInputError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")
    return value

PARAMETERS: dict[str, tuple[Any, str]] = {
    "scenario": ("", "the model and barriers: a shipped scenario name, MODULE:FUNCTION or "
                     "FILE.py:FUNCTION (when the node is not given a system in Python)"),
    "period": (0.0, "sampling period T in seconds (0: the scenario's)"),
    "shield_delay": (1, "tau_s: the instant k commits slot k + tau_s"),
    "backup_chain": (1, "certified backups chained with each commit"),
    "max_state_age": (0.0, "the oldest state used, seconds before the instant (0: one "
                           "period); older means the backup, never a guess"),
    "max_signal_age": (0.0, "the same for the exogenous signal (0: one period)"),
    "state_interface": ("array", "'odometry' (nav_msgs/Odometry through state_map) or "
                                 "'array' (stamped std_msgs/Float64MultiArray)"),
    "state_map": ("", "the Odometry field of each model state component, comma-separated "
                      "(position.x, orientation.yaw, linear.x, ...)"),
    "proposal_interface": ("array", "'array' (Float64MultiArray plan, data[0] its first "
                                    "slot), 'twist_stamped' (geometry_msgs/TwistStamped for "
                                    "the slot of its stamp) or 'twist' (geometry_msgs/Twist "
                                    "for the first slot still open, e.g. a Nav2 controller)"),
    "command_interface": ("array", "'array' (Float64MultiArray, data[0] the slot), "
                                   "'twist_stamped' (stamped with the slot's release time) "
                                   "or 'twist' (published at the slot's release)"),
    "input_map": ("", "the Twist field of each input component, comma-separated "
                      "(angular.z, linear.x, ...), for the twist interfaces"),
    "command_constants": ("", "other Twist fields of the command, 'field=value' "
                              "comma-separated (e.g. linear.x=1.0)"),
    "backend": ("auto", "the filter: 'compiled' (native, verified cache), 'python', or "
                        "'auto' (compiled when a C compiler is found)"),
    "fast_stage": ("auto", "the whole fast stage as one native call per instant: 'auto' "
                           "(when the filter is compiled and the fallback symbolic), "
                           "'native' (required) or 'python'"),
    "qos_depth": (10, "history depth of the reliable topics"),
    "frame_id": ("base_link", "header.frame_id of the commands"),
    "record_path": ("", "write the ticks and counts as JSON here at shutdown (empty: no)"),
}
"""The node's ROS parameters, each name with its default and its description."""


def parse_constants(text: str) -> dict[str, float]:
    """``"linear.x=1.0, angular.y=0"`` -> ``{"linear.x": 1.0, "angular.y": 0.0}``.

    Examples
    --------
    >>> parse_constants("linear.x=1.0")
    {'linear.x': 1.0}
    """
    out: dict[str, float] = {}
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        name, sep, value = item.partition("=")
        if not sep or name.strip() not in TWIST_FIELDS:
            raise InvalidInputError(f"command_constants: expected FIELD=VALUE with a field of "
                                    f"{', '.join(TWIST_FIELDS)}, got {item!r}")
        out[name.strip()] = float(value)
    return out


class _NodeClock:
    """The node's ROS clock in seconds since the node started: the clock the fast stage
    times its commits on (the same one the timer fires on and the stamps are read in)."""

    virtual = False

    def __init__(self, node: ShieldNode) -> None:
        self._node = node

    def now(self) -> float:
        return self._node._seconds(self._node.get_clock().now().nanoseconds)

    def sleep_until(self, t: float) -> None:
        while (remaining := t - self.now()) > 0:
            time.sleep(min(remaining, 0.01))


def _plain(value: Any) -> Any:
    """NumPy scalars and arrays in a record as plain JSON values."""
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _time_msg(ns: int) -> Any:
    return Time(nanoseconds=int(ns)).to_msg()


def _dim(label: str, size: int, stride: int) -> MultiArrayDimension:
    return MultiArrayDimension(label=label, size=int(size), stride=int(stride))


class ShieldNode(Node):
    """The shield as a ROS 2 node: planner proposals in, certified commands out.

    Parameters
    ----------
    system : DiscreteSystem, optional
        The model; default: the ``scenario`` parameter's.
    barriers : HighOrderCBF or sequence of HighOrderCBF, optional
        Default: the scenario's.
    fallback : callable, optional
        ``x -> u``, a fast backup policy filtered when no proposal for a slot arrived
        (default: hold the last proposal).
    shield : Shield or CompiledFilter, optional
        Default ``Shield(barriers)`` (compiled per the ``backend`` parameter).
    node_name : str
    **node_kwargs
        Passed to ``rclpy.node.Node`` (``context``, ``namespace``,
        ``parameter_overrides``, ``cli_args``).

    Notes
    -----
    Topics (relative names, remap them): subscribes ``state`` (``nav_msgs/Odometry`` or a
    stamped ``Float64MultiArray``), ``signal`` (stamped ``Float64MultiArray``, systems with
    an exogenous signal), ``proposal`` (``geometry_msgs/TwistStamped`` or a slot-stamped
    ``Float64MultiArray`` plan); publishes ``command`` (the same type as the proposals,
    stamped with its slot) at every period, ``plan_state`` (``Float64MultiArray``:
    ``data[0]`` the slot just committed, then ``xhat`` at that slot and the input committed:
    where a planner should plan from) and ``/diagnostics``. Parameters: :data:`PARAMETERS`.
    """

    def __init__(self, system: DiscreteSystem | None = None,
                 barriers: HighOrderCBF | Sequence[HighOrderCBF] | None = None, *,
                 fallback: Callable[[Any], Any] | None = None,
                 shield: Shield | CompiledFilter | None = None,
                 node_name: str = "delayshield_shield", **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        for name, (default, text) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(description=text))
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        period = float(p["period"])
        if system is None or barriers is None:
            if not p["scenario"]:
                raise InvalidInputError("ShieldNode needs a system and barriers, or the "
                                        "'scenario' parameter")
            from ..systems import resolve_scenario

            factory = resolve_scenario(str(p["scenario"]))
            scenario = factory(T=period) if period > 0 else factory()
            system = system or scenario.system
            barriers = barriers or scenario.barriers
            if period <= 0:
                period = float(scenario.T if scenario.T is not None else 0.05)
        if period <= 0:
            raise InvalidInputError("the 'period' parameter must be positive (seconds)")
        self.system = system
        self.barriers = ((barriers,) if isinstance(barriers, HighOrderCBF)
                         else tuple(barriers))
        backend = str(p["backend"])
        if backend not in ("auto", "compiled", "python"):
            raise InvalidInputError(f"backend must be auto, compiled or python, got {backend!r}")
        if shield is None:
            shield = Shield(list(self.barriers))
        if isinstance(shield, Shield) and backend != "python":
            shield = build_or_fall_back(shield.compile, backend == "compiled") or shield
        self.backend = "compiled" if isinstance(shield, CompiledFilter) else "python"
        self.margin = float((shield.shield if isinstance(shield, CompiledFilter)
                             else shield).margin)
        self.settings = ShieldSettings(
            period=period, shield_delay=int(p["shield_delay"]),
            backup_chain=int(p["backup_chain"]),
            max_state_age=float(p["max_state_age"]) or None,
            max_signal_age=float(p["max_signal_age"]) or None)
        self._epoch_ns = self.get_clock().now().nanoseconds
        self.logic = ShieldLogic.create(system, shield, self.settings, fallback=fallback,
                                        clock=_NodeClock(self),
                                        fast_stage=_choice(  # type: ignore[arg-type]
                                            p, "fast_stage", ("auto", "native", "python")))
        self.fast_stage = self.logic.fast.backend
        """``"native"`` (one C call per instant) or ``"python"``."""
        self.state_interface = _choice(p, "state_interface", STATE_INTERFACES)
        self.proposal_interface = _choice(p, "proposal_interface", COMMAND_INTERFACES)
        self.command_interface = _choice(p, "command_interface", COMMAND_INTERFACES)
        self.state_map = (parse_fields(p["state_map"], ODOMETRY_FIELDS, system.n_plant,
                                       "state_map")
                          if self.state_interface == "odometry" else ())
        self.input_map = (parse_fields(p["input_map"], TWIST_FIELDS, system.n_u, "input_map")
                          if any(i.startswith("twist") for i in
                                 (self.proposal_interface, self.command_interface)) else ())
        self.command_constants = parse_constants(str(p["command_constants"]))
        self.frame_id = str(p["frame_id"])
        self.record_path = str(p["record_path"])
        self._previous_state: np.ndarray | None = None

        depth = int(p["qos_depth"])
        reliable = QoSProfile(depth=depth)
        command_type = _MESSAGE[self.command_interface]
        state_type = _MESSAGE[self.state_interface]
        # measurements: best effort accepts reliable and best-effort publishers alike
        self.create_subscription(state_type, "state", self._on_state, qos_profile_sensor_data)
        if system.n_p:
            self.create_subscription(Float64MultiArray, "signal", self._on_signal,
                                     qos_profile_sensor_data)
        self.create_subscription(_MESSAGE[self.proposal_interface], "proposal",
                                 self._on_proposal, reliable)
        self.command_pub = self.create_publisher(command_type, "command", reliable)
        self.plan_state_pub = self.create_publisher(Float64MultiArray, "plan_state", reliable)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", reliable)
        self.timer = self.create_timer(period, self._on_timer)
        self.last_tick: Tick | None = None
        self.errors: list[str] = []
        # what arrived after the start, for the accounting of lost messages: the stamps of
        # the states (ROS nanoseconds) and the slots of the proposals
        self.arrivals: dict[str, deque[int]] = {"state": deque(maxlen=100_000),
                                                "proposal": deque(maxlen=100_000)}

    # ------------------------------------------------------------------ clock
    def _seconds(self, ns: int) -> float:
        return (int(ns) - self._epoch_ns) * 1e-9

    def _ns(self, seconds: float) -> int:
        return self._epoch_ns + round(seconds * 1e9)

    def _stamp(self, stamp: Any) -> float:
        return self._seconds(int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec))

    # ------------------------------------------------------------------ subscriptions
    def _on_state(self, msg: Any) -> None:
        try:
            if self.state_interface == "odometry":
                x = state_from_odometry(msg, self.state_map, self._previous_state)
                stamp = self._stamp(msg.header.stamp)
            else:
                t, rows = decode_stamped_array(msg, self.logic.n_state)
                if rows.shape[0] != 1:
                    raise InvalidInputError(f"a state message holds one state, got "
                                            f"{rows.shape[0]}")
                x, stamp = rows[0], self._seconds(round(t * 1e9))
        except (InvalidInputError, ValueError, AttributeError) as exc:
            self.logic.counts.states_rejected += 1
            self._warn(f"state refused: {exc}")
            return
        if self.logic.on_state(x, stamp):
            self._previous_state = x
            if self.logic.started:
                self.arrivals["state"].append(self._ns(stamp))

    def _on_signal(self, msg: Any) -> None:
        try:
            t, rows = decode_stamped_array(msg, self.system.n_p)
            if rows.shape[0] != 1:
                raise InvalidInputError("a signal message holds one signal value")
        except InvalidInputError as exc:
            self.logic.counts.signals_rejected += 1
            self._warn(f"signal refused: {exc}")
            return
        self.logic.on_signal(rows[0], self._seconds(round(t * 1e9)))

    def _on_proposal(self, msg: Any) -> None:
        if not self.logic.started:
            self.logic.counts.proposals += 1
            self.logic.counts.proposal_rows_late += 1
            return
        try:
            slot: int | None
            if self.proposal_interface == "twist_stamped":
                slot = self.logic.instant_of(self._stamp(msg.header.stamp))
                plan = input_from_twist(msg.twist, self.input_map).reshape(1, -1)
            elif self.proposal_interface == "twist":
                slot, plan = None, input_from_twist(msg, self.input_map).reshape(1, -1)
            else:
                value, plan = decode_stamped_array(msg, self.system.n_u)
                if value != round(value):
                    raise InvalidInputError(f"data[0] must be the slot (an integer), got "
                                            f"{value}")
                slot = int(value)
        except (InvalidInputError, ValueError, AttributeError) as exc:
            self.logic.counts.proposals_rejected += 1
            self._warn(f"proposal refused: {exc}")
            return
        if self.logic.on_proposal(slot, plan) or slot is not None:
            self.arrivals["proposal"].append(-1 if slot is None else int(slot))

    def _warn(self, text: str) -> None:
        self.get_logger().warning(text, throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ the instant
    def _on_timer(self) -> None:
        now = self._seconds(self.get_clock().now().nanoseconds)
        try:
            tick = self.logic.tick(now)
        except DelayShieldError as exc:  # an unsafe or infeasible start: not started
            text = str(exc).splitlines()[0]
            if len(self.errors) < 10:
                self.errors.append(text)
            self.get_logger().error(f"cannot start: {text}", throttle_duration_sec=5.0)
            self._publish_status(None, error=text)
            return
        if tick is None:
            self._publish_status(None)
            return
        self.last_tick = tick
        self._publish_command(tick)
        if tick.commit is not None and tick.commit.accepted:
            c = tick.commit
            msg = Float64MultiArray()
            encode_stamped_array(msg, c.slot, np.concatenate([c.x_predicted, c.u]), _dim,
                                 ("slot", "state_and_input"))
            self.plan_state_pub.publish(msg)
        self._publish_status(tick)

    def _publish_command(self, tick: Tick) -> None:
        rel = tick.release
        msg: Any
        if self.command_interface == "twist_stamped":
            msg = TwistStamped()
            msg.header.stamp = _time_msg(self._ns(tick.time))
            msg.header.frame_id = self.frame_id
            fill_twist(msg.twist, rel.u, self.input_map, self.command_constants)
        elif self.command_interface == "twist":
            msg = fill_twist(Twist(), rel.u, self.input_map, self.command_constants)
        else:
            msg = Float64MultiArray()
            encode_stamped_array(msg, rel.slot, rel.u, _dim)
        self.command_pub.publish(msg)

    def _publish_status(self, tick: Tick | None, error: str | None = None) -> None:
        status = DiagnosticStatus(name=f"{self.get_name()}: delayshield shield",
                                  hardware_id=self.get_fully_qualified_name())
        if tick is None:
            status.level = DiagnosticStatus.ERROR if error else DiagnosticStatus.WARN
            status.message = error or "waiting for a state (nothing is released yet)"
            values: dict[str, Any] = {"started": False}
        else:
            rel, c = tick.release, tick.commit
            fallback = tick.proposal_source not in ("fresh", "plan")
            if not rel.certified:
                level, message = DiagnosticStatus.ERROR, "uncertified release (held value)"
            elif tick.status != "committed":
                level, message = DiagnosticStatus.WARN, f"no commit: {tick.status}"
            elif fallback or rel.source != "committed":
                level, message = DiagnosticStatus.WARN, f"fallback ({tick.proposal_source}, " \
                                                        f"release {rel.source})"
            else:
                level, message = DiagnosticStatus.OK, "certified"
            status.level, status.message = level, message
            values = {
                "started": True, "slot": rel.slot, "release_source": rel.source,
                "certified": rel.certified, "status": tick.status,
                "shield_active": bool(c.modified) if c is not None else False,
                "fallback": fallback, "proposal_source": tick.proposal_source,
                "min_psi": c.psi if c is not None else math.nan,
                "state_age": tick.state_age, "latency": tick.latency,
                "lateness": tick.lateness, "backend": self.backend,
                "fast_stage": self.fast_stage,
            }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [status]
        self.diagnostics_pub.publish(array)

    # ------------------------------------------------------------------ records
    def record(self) -> dict[str, Any]:
        """The run so far: settings, counts and one row per tick (JSON-ready)."""
        rows = []
        for t in self.logic.ticks:
            c = t.commit
            rows.append({
                "instant": int(t.instant), "time": float(t.time), "now": float(t.now),
                "missed": int(t.missed), "status": t.status,
                "release_u": t.release.u.tolist(), "release_source": str(t.release.source),
                "release_certified": bool(t.release.certified),
                "state_age": float(t.state_age), "state_instant": int(t.state_instant),
                "signal_age": float(t.signal_age), "proposal_source": str(t.proposal_source),
                "proposal_age": int(t.proposal_age), "latency": float(t.latency),
                "commit": None if c is None else {
                    "slot": int(c.slot), "x_predicted": c.x_predicted.tolist(),
                    "u_nominal": c.u_nominal.tolist(), "u": c.u.tolist(),
                    "shield_active": bool(c.modified), "certified": bool(c.certified),
                    "psi": float(c.psi), "accepted": bool(c.accepted),
                    "backups": int(c.chain), "latency": float(c.latency),
                    "duration": float(c.duration), "chain_latency": float(c.chain_latency)},
            })
        return {"period": self.settings.period, "tau_s": self.settings.shield_delay,
                "backup_chain": self.settings.backup_chain, "backend": self.backend,
                "fast_stage": self.fast_stage,
                "margin": self.margin,
                "t0": self.logic.t0, "epoch_ns": self._epoch_ns,
                "summary": self.logic.summary(), "errors": list(self.errors),
                "last_error": self.logic.last_error,
                "arrivals": {k: list(v) for k, v in self.arrivals.items()}, "ticks": rows}

    def write_record(self, path: str | Path | None = None) -> Path | None:
        """Write :meth:`record` as JSON (to ``path``, else the ``record_path`` parameter)."""
        target = path or self.record_path
        if not target:
            return None
        out = Path(target)
        out.write_text(json.dumps(self.record(), default=_plain) + "\n")
        return out
