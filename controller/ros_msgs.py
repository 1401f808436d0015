"""CDR encoding and decoding of the ROS 2 standard messages on the zenoh interface (DESIGN §6).

The service speaks ``geometry_msgs/msg/PoseStamped`` (operator hand poses), ``sensor_msgs/msg/Joy``
(trigger = gripper, buttons = deadman and record) and ``sensor_msgs/msg/JointState`` (what the
arms measure), CDR-encoded, so that a ROS 2 system bridged with zenoh-bridge-ros2dds sees
ordinary topics. The wire format is ``rosbags``' (its ROS 2 Humble typestore; these three
definitions are identical in Jazzy), so the bytes are exactly what a ROS 2 node would send.

Everything that arrives from the network is untrusted. Every ``decode_*`` function turns any
problem with a payload -- not bytes, truncated, a different message type, NaN or infinite
numbers, a quaternion that is not unit length, arrays of the wrong length -- into one
:class:`MessageError` naming the message type and what was wrong, so a receiver needs exactly
one ``except`` clause and can never be crashed by a peer. The ``encode_*`` functions refuse
(with the same exception) what the decoder on the other side would refuse, so the service never
publishes a message its own peers would drop.

Conventions: ROS orders a quaternion ``(x, y, z, w)``; :class:`~drivers.types.Pose` holds
``quat_wxyz``. A header stamp ``(sec, nanosec)`` maps to ``stamp_s`` in [s] as
``sec + nanosec * 1e-9``; the stamp is carried, never judged here (staleness is judged by the
loop on its own clock, DESIGN §5).
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field, model_validator

from drivers.config import ConfigModel
from drivers.errors import AdaptorError
from drivers.types import Pose

__all__ = [
    "POSE_STAMPED",
    "JOY",
    "JOINT_STATE",
    "QUAT_NORM_TOLERANCE",
    "TRIGGER_RANGE_TOLERANCE",
    "MessageError",
    "StampedPose",
    "JoyInput",
    "JoyMapping",
    "JoyCommand",
    "NamedJointState",
    "encode_pose_stamped",
    "decode_pose_stamped",
    "encode_joy",
    "decode_joy",
    "map_joy",
    "encode_joint_state",
    "decode_joint_state",
]

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
JOY = "sensor_msgs/msg/Joy"
JOINT_STATE = "sensor_msgs/msg/JointState"

QUAT_NORM_TOLERANCE = 1e-3
"""Largest accepted ``| |q| - 1 |``. A float32 producer (a headset runtime, Unity) is off by
~1e-7; a quaternion off by more than 1e-3 is not a rotation someone meant, so it is refused
rather than silently renormalised into one."""

TRIGGER_RANGE_TOLERANCE = 0.05
"""How far, as a fraction of the released..pressed span, a trigger axis may overshoot before
:func:`map_joy` refuses it (small overshoots from a badly calibrated pad are clipped)."""

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1
_NS_PER_S = 1_000_000_000


class MessageError(AdaptorError, ValueError):
    """A payload (or a value to encode) is not a valid message of the expected type.

    Attributes:
        msgtype: the ROS message type concerned (``"sensor_msgs/msg/Joy"``).
        reason: what was wrong, with the offending value where there is one.
    """

    def __init__(self, msgtype: str, reason: str) -> None:
        self.msgtype = msgtype
        self.reason = reason
        super().__init__(f"{msgtype}: {reason}")


# -- values -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class StampedPose:
    """A decoded ``PoseStamped``: the pose (with ``stamp_s`` from the header) and its frame."""

    pose: Pose
    frame_id: str


@dataclass(frozen=True)
class JoyInput:
    """A decoded ``sensor_msgs/msg/Joy``, as sent: nothing is interpreted yet (see :func:`map_joy`).

    Attributes:
        stamp_s: header stamp [s].
        axes: axis values, conventionally in [-1, 1] (float32 on the wire).
        buttons: button states, 0 (released) or 1 (pressed).
    """

    stamp_s: float
    axes: tuple[float, ...]
    buttons: tuple[int, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_s", float(self.stamp_s))
        object.__setattr__(self, "axes", tuple(float(a) for a in self.axes))
        object.__setattr__(self, "buttons", tuple(int(b) for b in self.buttons))


@dataclass(frozen=True)
class JoyCommand:
    """What the operator's controller asks for, after :func:`map_joy`.

    Attributes:
        stamp_s: the Joy message's header stamp [s].
        gripper: gripper command in [0, 1], 0 closed .. 1 open (the convention of
            :class:`~controller.teleop.OperatorInput`): trigger released opens, pressed closes.
        deadman_pressed: the deadman (clutch) button is held: teleop may be engaged.
        record_pressed: the record button is held. This is a level; detecting the press
            (rising edge) that toggles recording is the caller's job.
    """

    stamp_s: float
    gripper: float
    deadman_pressed: bool
    record_pressed: bool


@dataclass(frozen=True)
class NamedJointState:
    """A decoded ``sensor_msgs/msg/JointState``: the joints of all arms, by name.

    Attributes:
        stamp_s: header stamp [s].
        names: (n,) joint names, unique.
        position_rad: (n,) positions [rad] ([m] for a prismatic joint, the ROS convention).
        velocity_rad_s: (n,) velocities [rad/s], or (0,) when the sender reported none.
        effort: (n,) efforts, [N·m] for revolute and [N] for prismatic joints, or (0,).
        frame_id: header frame (usually empty).
    """

    stamp_s: float
    names: tuple[str, ...]
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray
    effort: np.ndarray
    frame_id: str = ""


class JoyMapping(ConfigModel):
    """Which axis and buttons of the operator's ``Joy`` messages mean what.

    The indices depend on the operator application, so they have no defaults. The trigger
    range defaults to an XR controller's (0 released .. 1 pressed); a gamepad through the ROS
    ``joy`` node rests at 1.0 and reads -1.0 fully pressed (``trigger_released: 1.0``,
    ``trigger_pressed: -1.0``).

    Attributes:
        trigger_axis: index in ``axes`` of the analog trigger that drives the gripper.
        deadman_button: index in ``buttons`` of the deadman (clutch) button.
        record_button: index in ``buttons`` of the record button, or ``None`` for none.
        trigger_released: axis value with the trigger released (gripper fully open).
        trigger_pressed: axis value with the trigger fully pressed (gripper closed).
    """

    trigger_axis: int = Field(ge=0)
    deadman_button: int = Field(ge=0)
    record_button: int | None = Field(default=None, ge=0)
    trigger_released: float = Field(default=0.0, allow_inf_nan=False)
    trigger_pressed: float = Field(default=1.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _check(self) -> JoyMapping:
        if self.trigger_released == self.trigger_pressed:
            raise ValueError(
                f"trigger_released and trigger_pressed must differ, both are {self.trigger_released}"
            )
        if self.record_button is not None and self.record_button == self.deadman_button:
            raise ValueError(f"record_button and deadman_button are both button {self.deadman_button}")
        return self


# -- rosbags plumbing ---------------------------------------------------------------------------


@functools.cache
def _typestore() -> Any:
    """The ROS 2 Humble typestore, built on first use (~50 ms) rather than at import."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


@functools.cache
def _types() -> dict[str, Any]:
    types = _typestore().types
    return {name: types[name] for name in (
        "builtin_interfaces/msg/Time", "std_msgs/msg/Header", "geometry_msgs/msg/Pose",
        "geometry_msgs/msg/Point", "geometry_msgs/msg/Quaternion", POSE_STAMPED, JOY, JOINT_STATE,
    )}


def _serialize(message: object, msgtype: str) -> bytes:
    try:
        return bytes(_typestore().serialize_cdr(message, msgtype))
    except Exception as err:  # noqa: BLE001 -- a value rosbags cannot encode (a string too long, ...)
        raise MessageError(msgtype, f"cannot be serialised: {err}") from err


def _deserialize(payload: object, msgtype: str) -> Any:
    """rosbags' decode of ``payload``, with every failure turned into :class:`MessageError`."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError(msgtype, f"payload must be bytes, got {type(payload).__name__}")
    try:
        return _typestore().deserialize_cdr(payload, msgtype)
    except Exception as err:  # noqa: BLE001 -- the contract: a peer can never raise anything else
        raise MessageError(
            msgtype, f"not a valid CDR payload of this type ({len(payload)} bytes): {err}"
        ) from err


def _header(msgtype: str, stamp_s: float, frame_id: str) -> Any:
    if not isinstance(frame_id, str):
        raise MessageError(msgtype, f"frame_id must be a str, got {type(frame_id).__name__}")
    t = _types()
    sec, nanosec = _split_stamp(msgtype, stamp_s)
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                    frame_id=frame_id)


def _split_stamp(msgtype: str, stamp_s: float) -> tuple[int, int]:
    """``stamp_s`` [s] as ROS ``(sec, nanosec)``, nanosec in [0, 1e9)."""
    if not math.isfinite(stamp_s):
        raise MessageError(msgtype, f"stamp_s must be finite, got {stamp_s}")
    sec = math.floor(stamp_s)
    nanosec = round((stamp_s - sec) * _NS_PER_S)
    if nanosec >= _NS_PER_S:
        sec, nanosec = sec + 1, nanosec - _NS_PER_S
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise MessageError(msgtype, f"stamp_s {stamp_s} does not fit a ROS time (int32 seconds)")
    return sec, nanosec


def _stamp_s(msgtype: str, header: Any) -> float:
    nanosec = header.stamp.nanosec
    if nanosec >= _NS_PER_S:
        raise MessageError(msgtype, f"header.stamp.nanosec must be below 1e9, got {nanosec}")
    return header.stamp.sec + nanosec * 1e-9


def _check_finite(msgtype: str, what: str, values: np.ndarray) -> None:
    if not np.isfinite(values).all():
        raise MessageError(msgtype, f"{what} must be finite, got {values.tolist()}")


def _check_quaternion(msgtype: str, xyzw: tuple[float, float, float, float], tol: float) -> float:
    """Norm of ``xyzw``, after checking it is finite and unit within ``tol``."""
    if not all(math.isfinite(v) for v in xyzw):
        raise MessageError(msgtype, f"orientation must be finite, got (x, y, z, w) = {xyzw}")
    norm = math.sqrt(sum(v * v for v in xyzw))
    if abs(norm - 1.0) > tol:
        raise MessageError(
            msgtype, f"orientation must be a unit quaternion: |q| = {norm:.6g}, allowed 1 ± {tol:g}"
        )
    return norm


# -- PoseStamped ------------------------------------------------------------------------------


def encode_pose_stamped(pose: Pose, frame_id: str = "", quat_norm_tol: float = QUAT_NORM_TOLERANCE) -> bytes:
    """CDR bytes of a ``geometry_msgs/msg/PoseStamped`` holding ``pose`` in ``frame_id``.

    Raises:
        MessageError: a non-finite position or stamp, a quaternion that is not unit within
            ``quat_norm_tol``, a stamp outside the int32 seconds of ROS time.
    """
    p = pose.position_m.tolist()
    w, x, y, z = pose.quat_wxyz.tolist()
    if not all(math.isfinite(v) for v in p):
        raise MessageError(POSE_STAMPED, f"position_m must be finite, got {p}")
    _check_quaternion(POSE_STAMPED, (x, y, z, w), quat_norm_tol)
    t = _types()
    msg = t[POSE_STAMPED](
        header=_header(POSE_STAMPED, pose.stamp_s, frame_id),
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
        ),
    )
    return _serialize(msg, POSE_STAMPED)


def decode_pose_stamped(payload: bytes | bytearray | memoryview,
                        quat_norm_tol: float = QUAT_NORM_TOLERANCE) -> StampedPose:
    """The pose in a ``geometry_msgs/msg/PoseStamped`` payload.

    The quaternion is renormalised (it is within ``quat_norm_tol`` of unit length, so this only
    removes the sender's rounding) and reordered to ``quat_wxyz``.

    Raises:
        MessageError: not bytes, not a PoseStamped, non-finite numbers, ``nanosec >= 1e9``, a
            quaternion off unit length by more than ``quat_norm_tol``.
    """
    fields = _pose_stamped_fields(payload)
    if fields is None:  # not the plain layout: rosbags decides (and names what is wrong)
        msg = _deserialize(payload, POSE_STAMPED)
        pos, ori = msg.pose.position, msg.pose.orientation
        stamp = msg.header.stamp
        fields = (stamp.sec, stamp.nanosec, msg.header.frame_id, (pos.x, pos.y, pos.z, ori.x, ori.y, ori.z, ori.w))
    sec, nanosec, frame_id, (px, py, pz, qx, qy, qz, qw) = fields
    if nanosec >= _NS_PER_S:
        raise MessageError(POSE_STAMPED, f"header.stamp.nanosec must be below 1e9, got {nanosec}")
    position = (px, py, pz)
    if not all(math.isfinite(v) for v in position):
        raise MessageError(POSE_STAMPED, f"position must be finite, got {position}")
    norm = _check_quaternion(POSE_STAMPED, (qx, qy, qz, qw), quat_norm_tol)
    quat_wxyz = np.array((qw, qx, qy, qz)) / norm
    return StampedPose(Pose(np.array(position), quat_wxyz, sec + nanosec * 1e-9), frame_id)


_POSE_HEAD = {0: struct.Struct(">iII"), 1: struct.Struct("<iII")}  # stamp sec, nanosec; frame_id's length
_POSE_BODY = {0: struct.Struct(">7d"), 1: struct.Struct("<7d")}  # position xyz, orientation xyzw


def _pose_stamped_fields(payload: object) -> tuple[int, int, str, tuple[float, ...]] | None:
    """``(sec, nanosec, frame_id, (x, y, z, qx, qy, qz, qw))`` of a PoseStamped in CDR, read with
    two ``struct`` calls; ``None`` for anything else, to be left to rosbags.

    rosbags' generated decoder costs ~15 us per pose warm and ~115 us when the caches are cold,
    as they are in every control tick of a busy host; the pose is decoded inside the tick,
    between zenoh's queue and the first frame out. This reads the same layout (XCDR1, either
    byte order: the header's stamp and frame_id, then the pose aligned to 8 bytes) and accepts
    exactly what rosbags accepts, byte for byte (a NUL-terminated UTF-8 frame_id of at least
    the NUL, at most 3 trailing bytes); ``tests/test_ros_msgs.py`` holds it to rosbags on valid,
    truncated, corrupted and random payloads.
    """
    if type(payload) is not bytes and type(payload) is not bytearray:
        return None
    n = len(payload)
    if n < 16 or payload[0] != 0 or payload[1] not in (0, 1):
        return None
    order = payload[1]
    sec, nanosec, size = _POSE_HEAD[order].unpack_from(payload, 4)
    end = 16 + size  # the body starts at 4; the string's bytes at body offset 12
    if size < 1 or end > n or payload[end - 1] != 0:
        return None
    try:
        frame_id = payload[16 : end - 1].decode()
    except UnicodeDecodeError:
        return None
    body = (end - 4 + 7) & -8  # body offset of the pose
    if body + 56 + 4 > n or body + 56 + 4 + 3 < n:
        return None
    return sec, nanosec, frame_id, _POSE_BODY[order].unpack_from(payload, body + 4)


# -- Joy --------------------------------------------------------------------------------------


def encode_joy(joy: JoyInput, frame_id: str = "") -> bytes:
    """CDR bytes of a ``sensor_msgs/msg/Joy`` (axes become float32, buttons int32).

    Raises:
        MessageError: a non-finite axis or stamp, a button other than 0 or 1.
    """
    axes = np.array(joy.axes, dtype=np.float32)
    _check_finite(JOY, "axes", axes)
    if any(b not in (0, 1) for b in joy.buttons):
        raise MessageError(JOY, f"buttons must be 0 or 1, got {list(joy.buttons)}")
    msg = _types()[JOY](header=_header(JOY, joy.stamp_s, frame_id), axes=axes,
                        buttons=np.array(joy.buttons, dtype=np.int32))
    return _serialize(msg, JOY)


def decode_joy(payload: bytes | bytearray | memoryview) -> JoyInput:
    """The axes and buttons of a ``sensor_msgs/msg/Joy`` payload, uninterpreted.

    Buttons must be 0 or 1: any other value means the payload is not what it claims (or the
    operator app is mis-mapped), and a deadman must never be read from such a message.

    Raises:
        MessageError: not bytes, not a Joy, a non-finite axis, a button other than 0 or 1,
            ``nanosec >= 1e9``.
    """
    msg = _deserialize(payload, JOY)
    stamp_s = _stamp_s(JOY, msg.header)
    _check_finite(JOY, "axes", msg.axes)
    buttons = msg.buttons.tolist()
    if any(b not in (0, 1) for b in buttons):
        raise MessageError(JOY, f"buttons must be 0 or 1, got {buttons}")
    return JoyInput(stamp_s, tuple(msg.axes.tolist()), tuple(buttons))


def map_joy(joy: JoyInput, mapping: JoyMapping) -> JoyCommand:
    """Interpret ``joy`` through ``mapping``: the gripper command and the two buttons.

    The trigger's position between ``trigger_released`` (0) and ``trigger_pressed`` (1) is its
    pressed fraction ``f``, clipped to [0, 1] when it overshoots by at most
    ``TRIGGER_RANGE_TOLERANCE``; the gripper command is ``1 - f`` (released = open).

    Raises:
        MessageError: the message has too few axes or buttons for ``mapping``, or the trigger
            is further outside its range than the tolerance (a wrong axis or a wrong range).
    """
    if mapping.trigger_axis >= len(joy.axes):
        raise MessageError(JOY, f"trigger_axis is {mapping.trigger_axis} but the message has "
                                f"{len(joy.axes)} axes")
    needed = max(mapping.deadman_button, -1 if mapping.record_button is None else mapping.record_button)
    if needed >= len(joy.buttons):
        raise MessageError(JOY, f"the mapping reads button {needed} but the message has "
                                f"{len(joy.buttons)} buttons")
    value = joy.axes[mapping.trigger_axis]
    fraction = (value - mapping.trigger_released) / (mapping.trigger_pressed - mapping.trigger_released)
    if not -TRIGGER_RANGE_TOLERANCE <= fraction <= 1.0 + TRIGGER_RANGE_TOLERANCE:
        raise MessageError(
            JOY, f"trigger axis {mapping.trigger_axis} = {value:g} is outside its range "
                 f"[{mapping.trigger_released:g} released, {mapping.trigger_pressed:g} pressed]",
        )
    fraction = min(max(fraction, 0.0), 1.0)
    record = mapping.record_button is not None and joy.buttons[mapping.record_button] == 1
    return JoyCommand(joy.stamp_s, 1.0 - fraction, joy.buttons[mapping.deadman_button] == 1, record)


# -- JointState -------------------------------------------------------------------------------


def _joint_arrays(names: tuple[str, ...], position_rad: Any, velocity_rad_s: Any,
                  effort: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check the JointState invariants shared by encode and decode; return float64 arrays."""
    n = len(names)
    if len(set(names)) != n:
        raise MessageError(JOINT_STATE, f"joint names must be unique, got {list(names)}")
    if any(not name for name in names):
        raise MessageError(JOINT_STATE, f"joint names must not be empty, got {list(names)}")
    arrays = []
    for what, values, optional in (("position", position_rad, False), ("velocity", velocity_rad_s, True),
                                   ("effort", effort, True)):
        try:  # a copy: a decoded array may be a view into the caller's (reusable) buffer
            arr = np.array(() if values is None else values, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise MessageError(JOINT_STATE, f"{what} must be numbers, got {values!r}") from err
        if arr.ndim != 1 or (arr.shape[0] != n and not (optional and arr.shape[0] == 0)):
            allowed = f"{n}" + (" or 0" if optional else "")
            raise MessageError(JOINT_STATE, f"{what} has shape {arr.shape} but there are {n} joint "
                                            f"names: expected length {allowed}")
        _check_finite(JOINT_STATE, what, arr)
        arrays.append(arr)
    return arrays[0], arrays[1], arrays[2]


def encode_joint_state(stamp_s: float, names: tuple[str, ...] | list[str], position_rad: Any,
                       velocity_rad_s: Any = None, effort: Any = None, frame_id: str = "") -> bytes:
    """CDR bytes of a ``sensor_msgs/msg/JointState``.

    Args:
        stamp_s: measurement time [s].
        names: (n,) unique joint names (every arm's, prefixed by the caller as needed).
        position_rad: (n,) positions [rad] ([m] for prismatic joints).
        velocity_rad_s: (n,) velocities [rad/s], or ``None`` to send none.
        effort: (n,) efforts [N·m] / [N], or ``None`` to send none.
        frame_id: header frame, usually empty.

    Raises:
        MessageError: lengths that do not match ``names``, duplicate or empty names,
            non-finite values or stamp.
    """
    names = tuple(names)
    if not all(isinstance(name, str) for name in names):
        raise MessageError(JOINT_STATE, f"joint names must be str, got {list(names)}")
    position, velocity, eff = _joint_arrays(names, position_rad, velocity_rad_s, effort)
    msg = _types()[JOINT_STATE](header=_header(JOINT_STATE, stamp_s, frame_id), name=list(names),
                                position=position, velocity=velocity, effort=eff)
    return _serialize(msg, JOINT_STATE)


def decode_joint_state(payload: bytes | bytearray | memoryview) -> NamedJointState:
    """The joints in a ``sensor_msgs/msg/JointState`` payload (arrays read-only).

    Raises:
        MessageError: not bytes, not a JointState, position length other than the number of
            names, velocity or effort length other than that or 0, duplicate or empty names,
            non-finite values, ``nanosec >= 1e9``.
    """
    msg = _deserialize(payload, JOINT_STATE)
    stamp_s = _stamp_s(JOINT_STATE, msg.header)
    names = tuple(msg.name)
    position, velocity, effort = _joint_arrays(names, msg.position, msg.velocity, msg.effort)
    for arr in (position, velocity, effort):
        arr.setflags(write=False)
    return NamedJointState(stamp_s, names, position, velocity, effort, msg.header.frame_id)
