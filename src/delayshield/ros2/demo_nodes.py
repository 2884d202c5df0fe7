"""The demo's other two nodes: a simulated robot (a scenario's model) and a nominal (its MPC).

:class:`RobotNode` is slot-synchronous: each command it receives is applied for one model
step (the scenario's plant, with optional model mismatch), and the state at the start of
that slot is published first (its exogenous signal, if any, on its own topic). Before the
first command it holds still and publishes its initial state every period. A command that
never arrives is replaced by the held one (counted as dropped). Array commands carry their
slot; with ``twist_stamped`` the slot is read off the stamp, the first command received
being slot 0; with a plain ``twist`` each command is the next slot.

:class:`NominalNode` plans from where the shield says the robot will be: on each
``plan_state`` (the slot just committed, the state predicted there and its input) it steps
the model once and proposes, for the slot after, the scenario's MPC plan (or its nominal
law). It runs in its own process, as a real planner would: the MPC holds the interpreter
lock while IPOPT solves.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ..errors import InvalidInputError
from ..runtime.plant import SimulatedPlant
from ..systems import Scenario, resolve_scenario
from .codec import (
    ODOMETRY_FIELDS,
    TWIST_FIELDS,
    decode_stamped_array,
    encode_stamped_array,
    fill_odometry,
    input_from_twist,
    parse_fields,
    stamp_seconds,
)

__all__ = ["NominalNode", "RobotNode", "load_scenario"]


def _dim(label: str, size: int, stride: int) -> MultiArrayDimension:
    return MultiArrayDimension(label=label, size=int(size), stride=int(stride))


def _write_json(path: str, record: dict[str, Any]) -> Path | None:
    if not path:
        return None
    out = Path(path)
    out.write_text(json.dumps(record) + "\n")
    return out


def load_scenario(spec: str, period: float, mismatch: float = 1.0) -> tuple[Scenario, float]:
    """The scenario of a spec built with the period (``0``: its own) and the mismatch."""
    factory = resolve_scenario(spec)
    kw: dict[str, Any] = {}
    if period > 0:
        kw["T"] = period
    if mismatch != 1.0:
        kw["mismatch"] = mismatch
    scenario = factory(**kw)
    T = period if period > 0 else float(scenario.T if scenario.T is not None else 0.05)
    return scenario, T


def _declare(node: Node, params: dict[str, tuple[Any, str]]) -> dict[str, Any]:
    for name, (default, text) in params.items():
        node.declare_parameter(name, default, ParameterDescriptor(description=text))
    return {name: node.get_parameter(name).value for name in params}


class RobotNode(Node):
    """A simulated robot: commands in, its state (and signal) out, one model step per slot.

    ROS parameters: ``scenario``, ``period`` (0: the scenario's), ``mismatch`` (the
    scenario's plant-parameter factor), ``state_interface``/``state_map`` and
    ``command_interface``/``input_map`` (as :class:`ShieldNode`'s), ``record_path``.
    """

    PARAMETERS: ClassVar[dict[str, tuple[Any, str]]] = {
        "scenario": ("unicycle", "the scenario whose plant is simulated"),
        "period": (0.0, "sampling period in seconds (0: the scenario's)"),
        "mismatch": (1.0, "the scenario's plant-parameter factor (1: the model itself)"),
        "state_interface": ("array", "'array' or 'odometry' (through state_map)"),
        "state_map": ("", "the Odometry field of each state component"),
        "command_interface": ("array", "'array', 'twist_stamped' or 'twist'"),
        "input_map": ("", "the Twist field of each input component"),
        "record_path": ("", "write the true states and commands as JSON at shutdown"),
    }

    def __init__(self, node_name: str = "delayshield_robot", **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        p = _declare(self, self.PARAMETERS)
        scenario, self.period = load_scenario(str(p["scenario"]), float(p["period"]),
                                              float(p["mismatch"]))
        self.model = scenario.system
        self.plant = SimulatedPlant(scenario.plant_system, scenario.x0)
        self.state_interface = str(p["state_interface"])
        self.command_interface = str(p["command_interface"])
        if self.state_interface not in ("array", "odometry"):
            raise InvalidInputError(f"state_interface: array or odometry, got "
                                    f"{self.state_interface!r}")
        if self.command_interface not in ("array", "twist_stamped", "twist"):
            raise InvalidInputError(f"command_interface: array, twist_stamped or twist, got "
                                    f"{self.command_interface!r}")
        self.state_map = (parse_fields(p["state_map"], ODOMETRY_FIELDS, self.model.n_plant,
                                       "state_map")
                          if self.state_interface == "odometry" else ())
        self.input_map = (parse_fields(p["input_map"], TWIST_FIELDS, self.model.n_u,
                                       "input_map")
                          if self.command_interface != "array" else ())
        self.record_path = str(p["record_path"])
        command_type = {"array": Float64MultiArray, "twist_stamped": TwistStamped,
                        "twist": Twist}[self.command_interface]
        reliable = QoSProfile(depth=10)
        self.create_subscription(command_type, "command", self._on_command, reliable)
        self.state_pub = self.create_publisher(
            Odometry if self.state_interface == "odometry" else Float64MultiArray, "state",
            reliable)
        self.signal_pub = (self.create_publisher(Float64MultiArray, "signal", reliable)
                           if self.model.n_p else None)
        self.timer = self.create_timer(self.period, self._before_start)
        self.slot: int | None = None
        self._first_stamp = 0.0
        self.held = np.zeros(self.model.n_u)
        self.rows: list[dict[str, Any]] = []
        self.state_stamps: list[int] = []
        self.counts = {"commands_received": 0, "commands_dropped": 0, "commands_duplicate": 0,
                       "states_published": 0}

    def _before_start(self) -> None:
        if self.slot is None:
            self._publish_state()

    def _publish_state(self) -> None:
        now = self.get_clock().now()
        z = self.plant.read_state()
        x = z[: self.model.n_plant]
        if self.state_interface == "odometry":
            msg = Odometry()
            msg.header.stamp = now.to_msg()
            msg.header.frame_id = "odom"
            msg.child_frame_id = "base_link"
            fill_odometry(msg, x, self.state_map)
        else:
            msg = Float64MultiArray()
            encode_stamped_array(msg, now.nanoseconds * 1e-9, x, _dim, ("time", "state"))
        self.state_pub.publish(msg)
        self.state_stamps.append(now.nanoseconds)
        if self.signal_pub is not None:
            sig = Float64MultiArray()
            encode_stamped_array(sig, now.nanoseconds * 1e-9, z[self.model.n_plant:], _dim,
                                 ("time", "signal"))
            self.signal_pub.publish(sig)
        self.counts["states_published"] += 1

    def _slot_and_input(self, msg: Any) -> tuple[int, np.ndarray]:
        if self.command_interface == "array":
            value, rows = decode_stamped_array(msg, self.model.n_u)
            return round(value), rows[0]
        if self.command_interface == "twist":
            return (0 if self.slot is None else self.slot + 1), input_from_twist(
                msg, self.input_map)
        t = stamp_seconds(msg.header.stamp)
        if self.slot is None:
            self._first_stamp = t
            return 0, input_from_twist(msg.twist, self.input_map)
        return (round((t - self._first_stamp) / self.period),
                input_from_twist(msg.twist, self.input_map))

    def _on_command(self, msg: Any) -> None:
        try:
            slot, u = self._slot_and_input(msg)
        except (InvalidInputError, ValueError):
            return
        self.counts["commands_received"] += 1
        if self.slot is not None and slot <= self.slot:
            self.counts["commands_duplicate"] += 1
            return
        if self.slot is not None:
            for missing in range(self.slot + 1, slot):  # never arrived: the input is held
                self.counts["commands_dropped"] += 1
                self._apply(missing, self.held, received=False)
        self._publish_state()  # the state at the start of this slot
        self._apply(slot, u, received=True)

    def _apply(self, slot: int, u: np.ndarray, *, received: bool) -> None:
        z = self.plant.read_state()
        self.rows.append({"slot": slot, "state": z.tolist(), "u": u.tolist(),
                          "received": received, "time_ns": self.get_clock().now().nanoseconds})
        self.plant.apply(u)
        self.slot, self.held = slot, u.copy()

    def record(self) -> dict[str, Any]:
        """The true states at the start of each slot, the inputs applied, the counts."""
        return {"period": self.period, "counts": dict(self.counts), "rows": self.rows,
                "state_stamps_ns": self.state_stamps,
                "final_state": self.plant.read_state().tolist(),
                "final_slot": None if self.slot is None else self.slot + 1}

    def write_record(self) -> Path | None:
        """Write ``record()`` to the ``record_path`` parameter (if set)."""
        return _write_json(self.record_path, self.record())


class NominalNode(Node):
    """The scenario's nominal as a planner: ``plan_state`` in, slot-stamped plans out.

    ROS parameters: ``scenario``, ``period``, ``nominal`` (``"mpc"``: the scenario's MPC,
    ``"paper"``: its nominal law), ``horizon`` (MPC steps), ``plan`` (propose the whole MPC
    plan, not its first input), ``record_path``.
    """

    PARAMETERS: ClassVar[dict[str, tuple[Any, str]]] = {
        "scenario": ("unicycle", "the scenario whose nominal plans"),
        "period": (0.0, "sampling period in seconds (0: the scenario's)"),
        "nominal": ("mpc", "'mpc' (Scenario.make_mpc) or 'paper' (the scenario's law)"),
        "horizon": (30, "MPC prediction steps"),
        "plan": (True, "propose the whole MPC plan (later rows cover late answers)"),
        "record_path": ("", "write the computations as JSON at shutdown"),
    }

    def __init__(self, node_name: str = "delayshield_nominal", **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        p = _declare(self, self.PARAMETERS)
        scenario, self.period = load_scenario(str(p["scenario"]), float(p["period"]))
        self.model = scenario.system
        kind = str(p["nominal"])
        if kind == "mpc":
            if scenario.make_mpc is None:
                raise InvalidInputError(f"the scenario {p['scenario']} has no MPC; use "
                                        "nominal:=paper")
            mpc: Any = scenario.make_mpc(int(p["horizon"]))
            self.nominal = mpc.plan if bool(p["plan"]) else mpc
        elif kind == "paper":
            self.nominal = scenario.nominal
        else:
            raise InvalidInputError(f"nominal must be mpc or paper, got {kind!r}")
        self.kind = kind
        self.record_path = str(p["record_path"])
        # the latest request only: a planner that is still computing skips the older ones
        self.create_subscription(Float64MultiArray, "plan_state", self._on_plan_state,
                                 QoSProfile(depth=1))
        self.proposal_pub = self.create_publisher(Float64MultiArray, "proposal",
                                                  QoSProfile(depth=10))
        self.rows: list[dict[str, Any]] = []
        self.counts = {"requests_received": 0, "proposals_published": 0, "failures": 0}

    def _on_plan_state(self, msg: Any) -> None:
        n_x, n_u = self.model.n_x, self.model.n_u
        try:
            slot, rows = decode_stamped_array(msg, n_x + n_u)
        except InvalidInputError:
            return
        self.counts["requests_received"] += 1
        started = self.get_clock().now().nanoseconds
        z = self.model.step(rows[0, :n_x], rows[0, n_x:])  # the state at the slot after
        target = round(slot) + 1
        error = None
        try:
            plan = np.asarray(self.nominal(z), dtype=float).reshape(-1, n_u)
            if not np.all(np.isfinite(plan)):
                raise InvalidInputError("the nominal returned non-finite inputs")
        except Exception as exc:  # a failed computation is an outcome, not a crash
            error = f"{type(exc).__name__}: {exc}".splitlines()[0]
            self.counts["failures"] += 1
            plan = None
        finished = self.get_clock().now().nanoseconds
        if plan is not None:
            out = Float64MultiArray()
            encode_stamped_array(out, target, plan, _dim)
            self.proposal_pub.publish(out)
            self.counts["proposals_published"] += 1
        self.rows.append({"slot": target, "started_ns": started, "finished_ns": finished,
                          "rows": 0 if plan is None else int(plan.shape[0]), "error": error,
                          "perf": time.perf_counter()})

    def record(self) -> dict[str, Any]:
        return {"nominal": self.kind, "counts": dict(self.counts), "rows": self.rows}

    def write_record(self) -> Path | None:
        """Write ``record()`` to the ``record_path`` parameter (if set)."""
        return _write_json(self.record_path, self.record())
