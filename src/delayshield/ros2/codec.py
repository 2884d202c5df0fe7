"""Messages to arrays and back: the declared maps and the stamped array convention.

Nothing here imports ROS: the functions read and write message *attributes*, so any object
with the fields of ``nav_msgs/Odometry``, ``geometry_msgs/Twist`` or
``std_msgs/Float64MultiArray`` works (the node passes real messages; the tests pass plain
namespaces).

**A declared map** names, for each model state component (or input component), the message
field it is read from: ``("position.x", "position.y", "orientation.yaw")`` is the
unicycle's ``(x, y, theta)`` from an Odometry; ``("angular.z",)`` its turn rate in a Twist.
The Odometry fields are :data:`ODOMETRY_FIELDS` (pose position and roll/pitch/yaw of its
quaternion, twist linear and angular); the Twist fields :data:`TWIST_FIELDS`. Angles read
from a quaternion lie in ``(-pi, pi]``; a model whose heading is not periodic (the unicycle's
nominal steers ``theta`` back to 0, not to ``2 pi``) is given the heading *unwrapped* against
the previous measurement (:func:`state_from_odometry` with ``previous=``).

**Stamped arrays.** A ``Float64MultiArray`` carries its stamp in the one padding entry its
layout declares (``layout.data_offset = 1``, ``data[0]``), so standard tools still read the
array after it: a state or a signal carries its measurement time in seconds on the ROS
clock; a proposal or a command carries the slot it is for. A plan is ``N`` rows of ``n_u``
inputs for the slots ``slot, slot + 1, ...`` (``layout.dim = [("slot", N, N n_u),
("input", n_u, n_u)]``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InvalidInputError

__all__ = [
    "ODOMETRY_FIELDS",
    "TWIST_FIELDS",
    "decode_stamped_array",
    "encode_stamped_array",
    "fill_odometry",
    "fill_twist",
    "input_from_twist",
    "parse_fields",
    "quaternion_from_euler",
    "stamp_seconds",
    "state_from_odometry",
]

FloatArray = NDArray[np.float64]

_AXES = ("x", "y", "z")
ODOMETRY_FIELDS: tuple[str, ...] = (
    *(f"position.{a}" for a in _AXES),
    "orientation.roll", "orientation.pitch", "orientation.yaw",
    *(f"linear.{a}" for a in _AXES),
    *(f"angular.{a}" for a in _AXES),
)
"""Fields of ``nav_msgs/Odometry`` a state component can be read from (pose position,
orientation as roll/pitch/yaw, twist linear and angular velocity)."""

TWIST_FIELDS: tuple[str, ...] = (*(f"linear.{a}" for a in _AXES),
                                 *(f"angular.{a}" for a in _AXES))
"""Fields of ``geometry_msgs/Twist`` an input component can be read from or written to."""

_ANGLES = ("orientation.roll", "orientation.pitch", "orientation.yaw")


def parse_fields(fields: Sequence[str] | str, allowed: Sequence[str], n: int,
                 name: str) -> tuple[str, ...]:
    """A declared map: ``n`` field names out of ``allowed`` (a comma-separated string or a
    sequence).

    Examples
    --------
    >>> fields = "position.x, position.y, orientation.yaw"
    >>> parse_fields(fields, ODOMETRY_FIELDS, 3, "state_map")
    ('position.x', 'position.y', 'orientation.yaw')
    """
    items = [s.strip() for s in fields.split(",")] if isinstance(fields, str) else [
        str(s).strip() for s in fields]
    items = [s for s in items if s]
    if len(items) != n:
        raise InvalidInputError(f"{name} must name {n} fields (one per component), got "
                                f"{len(items)}: {items}")
    bad = [s for s in items if s not in allowed]
    if bad:
        raise InvalidInputError(f"{name}: unknown field(s) {bad}; expected some of "
                                f"{', '.join(allowed)}")
    return tuple(items)


def stamp_seconds(stamp: Any) -> float:
    """A ``builtin_interfaces/Time`` (``sec``, ``nanosec``) in seconds."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def euler_from_quaternion(q: Any) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` of a quaternion with fields ``x, y, z, w`` (ZYX convention)."""
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, ...]:
    """``(x, y, z, w)`` of the rotation ``yaw`` about z, then ``pitch`` about y, then ``roll``.

    Examples
    --------
    >>> [round(v, 6) for v in quaternion_from_euler(0.0, 0.0, math.pi / 2)]
    [0.0, 0.0, 0.707107, 0.707107]
    """
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def _unwrap(angle: float, previous: float) -> float:
    return angle + 2.0 * math.pi * round((previous - angle) / (2.0 * math.pi))


def state_from_odometry(msg: Any, fields: Sequence[str],
                        previous: FloatArray | None = None) -> FloatArray:
    """The model state read off an Odometry by a declared map.

    Parameters
    ----------
    msg : nav_msgs/Odometry
    fields : sequence of str
        One of :data:`ODOMETRY_FIELDS` per state component.
    previous : (n,) ndarray, optional
        The previous state read by the same map: angles are unwrapped against it (the
        nearest value ``angle + 2 pi n`` to the previous one).

    Examples
    --------
    >>> from types import SimpleNamespace as NS
    >>> pose = NS(position=NS(x=1.0, y=2.0, z=0.0),
    ...           orientation=NS(x=0.0, y=0.0, z=1.0, w=0.0))
    >>> odom = NS(pose=NS(pose=pose), twist=NS(twist=NS(linear=NS(x=0.5, y=0, z=0),
    ...                                                  angular=NS(x=0, y=0, z=0))))
    >>> xy_yaw = ("position.x", "position.y", "orientation.yaw")
    >>> state_from_odometry(odom, xy_yaw).round(6).tolist()
    [1.0, 2.0, 3.141593]
    >>> yaw = state_from_odometry(odom, ("orientation.yaw",), previous=np.array([-3.1]))
    >>> yaw.round(6).tolist()
    [-3.141593]
    """
    pose, twist = msg.pose.pose, msg.twist.twist
    euler: tuple[float, float, float] | None = None
    out = np.empty(len(fields))
    for i, name in enumerate(fields):
        group, axis = name.split(".")
        if group == "orientation":
            if euler is None:
                euler = euler_from_quaternion(pose.orientation)
            value = euler[_ANGLES.index(name)]
            if previous is not None and math.isfinite(float(previous[i])):
                value = _unwrap(value, float(previous[i]))
        elif group == "position":
            value = float(getattr(pose.position, axis))
        else:
            value = float(getattr(getattr(twist, group), axis))
        out[i] = value
    return out


def fill_odometry(msg: Any, x: Any, fields: Sequence[str]) -> Any:
    """Write a state into an Odometry by a declared map (the inverse of
    :func:`state_from_odometry`; unmapped angles are 0). Returns ``msg``."""
    values = np.asarray(x, dtype=float).reshape(-1)
    pose, twist = msg.pose.pose, msg.twist.twist
    angles = [0.0, 0.0, 0.0]
    for value, name in zip(values, fields, strict=True):
        group, axis = name.split(".")
        if group == "orientation":
            angles[_ANGLES.index(name)] = float(value)
        elif group == "position":
            setattr(pose.position, axis, float(value))
        else:
            setattr(getattr(twist, group), axis, float(value))
    q = quaternion_from_euler(*angles)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q
    return msg


def input_from_twist(twist: Any, fields: Sequence[str]) -> FloatArray:
    """The model input read off a Twist by a declared map (one of :data:`TWIST_FIELDS` per
    input component)."""
    out = np.empty(len(fields))
    for i, name in enumerate(fields):
        group, axis = name.split(".")
        out[i] = float(getattr(getattr(twist, group), axis))
    return out


def fill_twist(twist: Any, u: Any, fields: Sequence[str],
               constants: dict[str, float] | None = None) -> Any:
    """Write an input into a Twist by a declared map; ``constants`` sets other fields (a
    unicycle's constant forward speed as ``{"linear.x": V}``). Returns ``twist``."""
    for name, value in {**(constants or {}),
                        **dict(zip(fields, np.asarray(u, dtype=float).reshape(-1),
                                   strict=True))}.items():
        group, axis = name.split(".")
        setattr(getattr(twist, group), axis, float(value))
    return twist


def encode_stamped_array(msg: Any, stamp: float, rows: Any, dim_factory: Any,
                         labels: tuple[str, str] = ("slot", "input")) -> Any:
    """Fill a ``Float64MultiArray``: ``data = [stamp, *rows.ravel()]``, ``data_offset = 1``.

    ``rows`` is one vector (layout ``[(labels[1], n)]``) or an ``(N, m)`` array (layout
    ``[(labels[0], N, N m), (labels[1], m, m)]``); ``dim_factory(label, size, stride)``
    builds a ``std_msgs/MultiArrayDimension``. Returns ``msg``.
    """
    arr = np.asarray(rows, dtype=float)
    if arr.ndim == 1:
        dims = [dim_factory(labels[1], arr.size, arr.size)]
    elif arr.ndim == 2:
        n, m = arr.shape
        dims = [dim_factory(labels[0], n, n * m), dim_factory(labels[1], m, m)]
    else:
        raise InvalidInputError(f"rows must be a vector or a 2-d array, got shape {arr.shape}")
    msg.layout.dim = dims
    msg.layout.data_offset = 1
    msg.data = [float(stamp), *arr.reshape(-1).tolist()]
    return msg


def decode_stamped_array(msg: Any, width: int) -> tuple[float, FloatArray]:
    """``(stamp, rows)`` of a stamped ``Float64MultiArray``: ``rows`` has shape
    ``(N, width)``.

    Raises
    ------
    InvalidInputError
        ``data_offset`` is not 1, the entries after the stamp are not a whole number of
        rows of ``width``, or a value is not finite.

    Examples
    --------
    >>> from types import SimpleNamespace as NS
    >>> msg = encode_stamped_array(NS(layout=NS()), 7, [[0.5], [0.25]],
    ...                            lambda label, size, stride: (label, size, stride))
    >>> msg.data, msg.layout.dim
    ([7.0, 0.5, 0.25], [('slot', 2, 2), ('input', 1, 1)])
    >>> decode_stamped_array(msg, 1)
    (7.0, array([[0.5 ],
           [0.25]]))
    """
    offset = int(msg.layout.data_offset)
    if offset != 1:
        raise InvalidInputError(
            f"a stamped Float64MultiArray has layout.data_offset = 1 (data[0] the stamp or "
            f"slot), got {offset}")
    data = np.asarray(msg.data, dtype=float)
    body = data[1:]
    if data.size < 1 + width or body.size % width:
        raise InvalidInputError(f"expected the stamp and a whole number of rows of {width} "
                                f"values, got {data.size} entries")
    if not np.all(np.isfinite(data)):
        raise InvalidInputError("a stamped array must hold finite values")
    return float(data[0]), body.reshape(-1, width)
