"""Tests for ``controller/ros_msgs.py``: CDR encode/decode of PoseStamped, Joy and JointState.

The reference is rosbags itself, used directly: our bytes must equal what its typestores
(Humble and Jazzy) serialise for the same message, and every malformed payload -- built with
rosbags, so the CDR is otherwise valid, or cut and flipped at random -- must raise
``MessageError`` and nothing else.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pydantic
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

import controller.ros_msgs as ros_msgs
from controller.ros_msgs import (
    JOINT_STATE,
    JOY,
    POSE_STAMPED,
    JoyCommand,
    JoyInput,
    JoyMapping,
    MessageError,
    decode_joint_state,
    decode_joy,
    decode_pose_stamped,
    encode_joint_state,
    encode_joy,
    encode_pose_stamped,
    map_joy,
)
from drivers.errors import AdaptorError
from drivers.types import Pose

HUMBLE = get_typestore(Stores.ROS2_HUMBLE)
JAZZY = get_typestore(Stores.ROS2_JAZZY)
NAMES = tuple(f"{arm}_joint{i}" for arm in ("left", "right") for i in range(1, 8))
MAPPING = JoyMapping(trigger_axis=2, deadman_button=0, record_button=3)


# ------------------------------------------------------------------------------- helpers
def _header(store, sec: int = 12, nanosec: int = 500_000_000, frame_id: str = ""):
    t = store.types
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                    frame_id=frame_id)


def _raw_pose(xyz=(0.1, -0.2, 0.3), xyzw=(0.0, 0.0, 0.0, 1.0), sec=12, nanosec=500_000_000,
              frame_id="world", store=HUMBLE, little_endian=True) -> bytes:
    """A PoseStamped serialised by rosbags alone, whatever its values."""
    t = store.types
    msg = t[POSE_STAMPED](
        header=_header(store, sec, nanosec, frame_id),
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
            orientation=t["geometry_msgs/msg/Quaternion"](x=xyzw[0], y=xyzw[1], z=xyzw[2], w=xyzw[3]),
        ),
    )
    return bytes(store.serialize_cdr(msg, POSE_STAMPED, little_endian=little_endian))


def _raw_joy(axes=(0.0, 1.0, 0.25), buttons=(1, 0, 0, 1), sec=3, nanosec=0, store=HUMBLE) -> bytes:
    msg = store.types[JOY](header=_header(store, sec, nanosec), axes=np.array(axes, dtype=np.float32),
                           buttons=np.array(buttons, dtype=np.int32))
    return bytes(store.serialize_cdr(msg, JOY))


def _raw_joint_state(names=NAMES[:3], position=(0.1, 0.2, 0.3), velocity=(0.0, 0.0, 0.0),
                     effort=(), sec=5, nanosec=0, store=HUMBLE) -> bytes:
    msg = store.types[JOINT_STATE](header=_header(store, sec, nanosec), name=list(names),
                                   position=np.array(position, dtype=np.float64),
                                   velocity=np.array(velocity, dtype=np.float64),
                                   effort=np.array(effort, dtype=np.float64))
    return bytes(store.serialize_cdr(msg, JOINT_STATE))


def _quat_wxyz(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


unit_floats = st.floats(-10.0, 10.0, allow_nan=False)
stamps = st.floats(-1e6, 2e9, allow_nan=False)


# ------------------------------------------------------------------------------- PoseStamped
class TestPoseStamped:
    def test_bytes_equal_rosbags_humble_and_jazzy(self):
        pose = Pose([0.1, -0.2, 0.3], [0.5, 0.5, -0.5, 0.5], stamp_s=12.5)
        ours = encode_pose_stamped(pose, "world")
        # Pose is wxyz, ROS is xyzw.
        assert ours == _raw_pose(xyzw=(0.5, -0.5, 0.5, 0.5))
        assert ours == _raw_pose(xyzw=(0.5, -0.5, 0.5, 0.5), store=JAZZY)

    @settings(max_examples=200, deadline=None, derandomize=True, database=None)
    @given(st.tuples(unit_floats, unit_floats, unit_floats), st.integers(0, 2**32 - 1), stamps,
           st.text(max_size=20))
    def test_round_trip(self, xyz, quat_seed, stamp_s, frame_id):
        quat = _quat_wxyz(np.random.default_rng(quat_seed))
        pose = Pose(xyz, quat, stamp_s)
        decoded = decode_pose_stamped(encode_pose_stamped(pose, frame_id))
        np.testing.assert_array_equal(decoded.pose.position_m, pose.position_m)
        np.testing.assert_allclose(decoded.pose.quat_wxyz, pose.quat_wxyz, rtol=0, atol=1e-15)
        # ROS time has 1 ns resolution; adding sec and nanosec rounds to float64 once more.
        assert abs(decoded.pose.stamp_s - stamp_s) <= 1e-9 + math.ulp(stamp_s)
        assert decoded.frame_id == frame_id

    def test_decodes_what_rosbags_wrote_big_endian(self):
        decoded = decode_pose_stamped(_raw_pose(xyzw=(0.0, 1.0, 0.0, 0.0), little_endian=False))
        np.testing.assert_array_equal(decoded.pose.position_m, [0.1, -0.2, 0.3])
        np.testing.assert_array_equal(decoded.pose.quat_wxyz, [0.0, 0.0, 1.0, 0.0])
        assert decoded.pose.stamp_s == 12.5 and decoded.frame_id == "world"

    def test_accepts_bytearray_and_memoryview(self):
        raw = _raw_pose()
        for payload in (bytearray(raw), memoryview(raw)):
            assert decode_pose_stamped(payload).frame_id == "world"

    def test_near_unit_quaternion_is_renormalised(self):
        decoded = decode_pose_stamped(_raw_pose(xyzw=(0.0, 0.0, 0.0, 1.0005)))
        np.testing.assert_array_equal(decoded.pose.quat_wxyz, [1.0, 0.0, 0.0, 0.0])

    @pytest.mark.parametrize(("stamp_s", "sec", "nanosec"), [
        (0.0, 0, 0), (12.5, 12, 500_000_000), (1.9999999999, 2, 0), (-0.25, -1, 750_000_000),
        (1_700_000_000.123456, 1_700_000_000, 123_456_001),  # float64 resolution at epoch times
    ])
    def test_stamp_split(self, stamp_s, sec, nanosec):
        raw = encode_pose_stamped(Pose([0, 0, 0], [1, 0, 0, 0], stamp_s))
        msg = HUMBLE.deserialize_cdr(raw, POSE_STAMPED)
        assert msg.header.stamp.sec == sec
        assert abs(msg.header.stamp.nanosec - nanosec) <= 1
        assert 0 <= msg.header.stamp.nanosec < 1_000_000_000

    @pytest.mark.parametrize("raw", [
        _raw_pose(xyz=(math.nan, 0.0, 0.0)),
        _raw_pose(xyz=(0.0, math.inf, 0.0)),
        _raw_pose(xyz=(0.0, 0.0, -math.inf)),
        _raw_pose(xyzw=(math.nan, 0.0, 0.0, 1.0)),
        _raw_pose(xyzw=(0.0, 0.0, 0.0, math.inf)),
        _raw_pose(xyzw=(0.0, 0.0, 0.0, 0.0)),
        _raw_pose(xyzw=(0.0, 0.0, 0.0, 1.01)),
        _raw_pose(xyzw=(0.5, 0.5, 0.5, 0.4)),
        _raw_pose(nanosec=1_000_000_000),
    ], ids=["nan_x", "inf_y", "-inf_z", "nan_qx", "inf_qw", "zero_quat", "long_quat", "short_quat",
            "nanosec_1e9"])
    def test_bad_values_rejected(self, raw):
        with pytest.raises(MessageError) as err:
            decode_pose_stamped(raw)
        assert err.value.msgtype == POSE_STAMPED and POSE_STAMPED in str(err.value)

    def test_quaternion_tolerance_is_a_parameter(self):
        raw = _raw_pose(xyzw=(0.0, 0.0, 0.0, 1.01))
        assert decode_pose_stamped(raw, quat_norm_tol=0.02).pose.quat_wxyz[0] == 1.0
        with pytest.raises(MessageError, match="unit quaternion"):
            decode_pose_stamped(raw)

    @pytest.mark.parametrize("pose", [
        Pose([math.nan, 0, 0], [1, 0, 0, 0]),
        Pose([0, 0, 0], [2, 0, 0, 0]),
        Pose([0, 0, 0], [1, 0, 0, 0], stamp_s=math.inf),
        Pose([0, 0, 0], [1, 0, 0, 0], stamp_s=2.0**31),
    ], ids=["nan_position", "long_quat", "inf_stamp", "stamp_beyond_int32"])
    def test_encode_refuses_what_a_peer_would_reject(self, pose):
        with pytest.raises(MessageError):
            encode_pose_stamped(pose)

    def test_encode_refuses_non_str_frame(self):
        with pytest.raises(MessageError, match="frame_id"):
            encode_pose_stamped(Pose([0, 0, 0], [1, 0, 0, 0]), frame_id=3)  # type: ignore[arg-type]


    def test_the_struct_decoder_accepts_and_reads_exactly_what_rosbags_does(self, monkeypatch):
        """``decode_pose_stamped`` reads the plain layout with ``struct`` and leaves the rest to
        rosbags: on valid payloads (frame_ids of every length mod 8, UTF-8, both byte orders, 0-8
        trailing bytes), every truncation, bytes changed anywhere and random bytes, its result
        (the values, bit for bit, or a MessageError) must be the one rosbags alone gives."""
        rng = random.Random(99)
        valid = []
        for k in range(18):
            for little in (True, False):
                frame = "".join(rng.choice("abcxyz_/0") for _ in range(k)) if k < 16 else ("wörld", "🤖 arm")[k - 16]
                quat = _quat_wxyz(np.random.default_rng(k))
                raw = _raw_pose(xyz=tuple(rng.uniform(-2, 2) for _ in range(3)), xyzw=tuple(quat[[1, 2, 3, 0]]),
                                sec=rng.randrange(-2**31, 2**31), nanosec=rng.randrange(10**9), frame_id=frame,
                                little_endian=little)  # fmt: skip
                assert ros_msgs._pose_stamped_fields(raw) is not None  # the struct path reads it
                valid += [raw + bytes(t) for t in range(9)]
        bad_utf8 = bytearray(_raw_pose(frame_id="abcd"))
        bad_utf8[16:18] = b"\xff\xfe"
        payloads = list(valid) + [bytes(bad_utf8)]
        for raw in valid[::9]:
            payloads += [raw[:n] for n in range(len(raw))]
            for _ in range(60):
                changed = bytearray(raw)
                for _ in range(rng.randint(1, 3)):
                    changed[rng.randrange(len(changed))] = rng.choice((0, 1, 255, rng.randrange(256)))
                payloads.append(bytes(changed))
        payloads += [bytes(rng.randrange(256) for _ in range(rng.randrange(90))) for _ in range(300)]

        def outcome(payload):
            try:
                d = decode_pose_stamped(payload)
            except MessageError as err:
                return "error", str(err)
            return d.pose.position_m.tobytes(), d.pose.quat_wxyz.tobytes(), d.pose.stamp_s, d.frame_id

        fast = [outcome(p) for p in payloads]
        monkeypatch.setattr(ros_msgs, "_pose_stamped_fields", lambda payload: None)
        slow = [outcome(p) for p in payloads]
        accepted = 0
        for payload, a, b in zip(payloads, fast, slow):
            assert a == b, payload.hex()
            accepted += a[0] != "error"
        assert len(valid) <= accepted < len(payloads) - 1000  # both outcomes well covered


# ------------------------------------------------------------------------------- Joy
class TestJoy:
    def test_bytes_equal_rosbags(self):
        joy = JoyInput(3.0, (0.0, 1.0, 0.25), (1, 0, 0, 1))
        assert encode_joy(joy) == _raw_joy()
        assert encode_joy(joy) == _raw_joy(store=JAZZY)

    @settings(max_examples=200, deadline=None, derandomize=True, database=None)
    @given(st.lists(st.floats(-1.0, 1.0, width=32), max_size=12),
           st.lists(st.integers(0, 1), max_size=20), stamps)
    def test_round_trip(self, axes, buttons, stamp_s):
        joy = JoyInput(stamp_s, tuple(axes), tuple(buttons))
        decoded = decode_joy(encode_joy(joy))
        assert decoded.axes == joy.axes  # float32 values survive exactly
        assert decoded.buttons == joy.buttons
        assert math.isclose(decoded.stamp_s, stamp_s, rel_tol=1e-12, abs_tol=1e-9)

    def test_axes_are_float32_on_the_wire(self):
        decoded = decode_joy(encode_joy(JoyInput(0.0, (0.1,), ())))
        assert decoded.axes == (float(np.float32(0.1)),)

    @pytest.mark.parametrize("raw", [
        _raw_joy(axes=(0.0, math.nan)),
        _raw_joy(axes=(math.inf,)),
        _raw_joy(buttons=(1, 2)),
        _raw_joy(buttons=(-1,)),
        _raw_joy(nanosec=2_000_000_000),
    ], ids=["nan_axis", "inf_axis", "button_2", "button_-1", "nanosec"])
    def test_bad_values_rejected(self, raw):
        with pytest.raises(MessageError) as err:
            decode_joy(raw)
        assert err.value.msgtype == JOY

    @pytest.mark.parametrize("joy", [
        JoyInput(0.0, (math.nan,), ()),
        JoyInput(0.0, (), (3,)),
        JoyInput(math.nan, (), ()),
    ], ids=["nan_axis", "button_3", "nan_stamp"])
    def test_encode_refuses_what_a_peer_would_reject(self, joy):
        with pytest.raises(MessageError):
            encode_joy(joy)


class TestJoyMapping:
    @pytest.mark.parametrize(("trigger", "gripper"), [(0.0, 1.0), (1.0, 0.0), (0.25, 0.75),
                                                       (-0.04, 1.0), (1.04, 0.0)])
    def test_trigger_to_gripper(self, trigger, gripper):
        cmd = map_joy(JoyInput(1.0, (0.0, 0.0, trigger), (0, 0, 0, 0)), MAPPING)
        assert cmd.gripper == pytest.approx(gripper)
        assert 0.0 <= cmd.gripper <= 1.0

    def test_gamepad_range(self):
        mapping = JoyMapping(trigger_axis=0, deadman_button=1, trigger_released=1, trigger_pressed=-1)
        assert map_joy(JoyInput(0.0, (1.0,), (0, 1)), mapping).gripper == 1.0
        assert map_joy(JoyInput(0.0, (0.0,), (0, 1)), mapping).gripper == pytest.approx(0.5)
        assert map_joy(JoyInput(0.0, (-1.0,), (0, 1)), mapping).gripper == 0.0

    def test_buttons(self):
        joy = JoyInput(7.0, (0.0, 0.0, 0.0), (1, 0, 0, 1))
        assert map_joy(joy, MAPPING) == JoyCommand(7.0, 1.0, deadman_pressed=True, record_pressed=True)
        joy = JoyInput(7.0, (0.0, 0.0, 0.0), (0, 1, 1, 0))
        assert map_joy(joy, MAPPING) == JoyCommand(7.0, 1.0, deadman_pressed=False, record_pressed=False)
        no_record = JoyMapping(trigger_axis=0, deadman_button=0)
        assert not map_joy(JoyInput(0.0, (0.0,), (1,)), no_record).record_pressed

    @pytest.mark.parametrize(("joy", "match"), [
        (JoyInput(0.0, (0.0, 0.0), (0, 0, 0, 0)), "axes"),
        (JoyInput(0.0, (0.0, 0.0, 0.0), (0, 0, 0)), "buttons"),
        (JoyInput(0.0, (0.0, 0.0, 1.2), (0, 0, 0, 0)), "outside its range"),
        (JoyInput(0.0, (0.0, 0.0, -0.5), (0, 0, 0, 0)), "outside its range"),
    ], ids=["too_few_axes", "too_few_buttons", "trigger_over", "trigger_under"])
    def test_message_that_does_not_fit_the_mapping(self, joy, match):
        with pytest.raises(MessageError, match=match):
            map_joy(joy, MAPPING)

    @pytest.mark.parametrize("kwargs", [
        dict(trigger_axis=-1, deadman_button=0),
        dict(trigger_axis=0, deadman_button=1, record_button=1),
        dict(trigger_axis=0, deadman_button=0, trigger_released=0.5, trigger_pressed=0.5),
        dict(trigger_axis=0, deadman_button=0, trigger_pressed=math.inf),
        dict(trigger_axis=0, deadman_button=0, clutch_button=2),
        dict(trigger_axis="0", deadman_button=0),
        dict(deadman_button=0),
    ], ids=["negative_axis", "record_is_deadman", "empty_range", "inf", "unknown_key", "str_index",
            "missing_axis"])
    def test_invalid_config(self, kwargs):
        with pytest.raises(pydantic.ValidationError):
            JoyMapping(**kwargs)


# ------------------------------------------------------------------------------- JointState
class TestJointState:
    def test_bytes_equal_rosbags(self):
        ours = encode_joint_state(5.0, NAMES[:3], [0.1, 0.2, 0.3], [0.0, 0.0, 0.0])
        assert ours == _raw_joint_state()
        assert ours == _raw_joint_state(store=JAZZY)

    def test_round_trip(self):
        rng = np.random.default_rng(7)
        q, dq, tau = rng.normal(size=(3, len(NAMES)))
        decoded = decode_joint_state(encode_joint_state(1234.25, NAMES, q, dq, tau, frame_id="base"))
        assert decoded.names == NAMES and decoded.stamp_s == 1234.25 and decoded.frame_id == "base"
        np.testing.assert_array_equal(decoded.position_rad, q)
        np.testing.assert_array_equal(decoded.velocity_rad_s, dq)
        np.testing.assert_array_equal(decoded.effort, tau)
        assert not decoded.position_rad.flags.writeable

    def test_velocity_and_effort_optional(self):
        decoded = decode_joint_state(encode_joint_state(0.0, ["a"], [1.0]))
        assert decoded.velocity_rad_s.shape == (0,) and decoded.effort.shape == (0,)

    def test_decoded_arrays_do_not_alias_the_payload(self):
        payload = bytearray(_raw_joint_state())
        decoded = decode_joint_state(payload)
        payload[:] = bytes(len(payload))
        np.testing.assert_array_equal(decoded.position_rad, [0.1, 0.2, 0.3])

    @pytest.mark.parametrize("raw", [
        _raw_joint_state(position=(0.1, 0.2)),
        _raw_joint_state(position=(0.1, 0.2, 0.3, 0.4)),
        _raw_joint_state(velocity=(0.0,)),
        _raw_joint_state(effort=(0.0, 0.0)),
        _raw_joint_state(names=("a", "a", "b")),
        _raw_joint_state(names=("a", "", "b")),
        _raw_joint_state(position=(0.1, math.nan, 0.3)),
        _raw_joint_state(velocity=(0.0, math.inf, 0.0)),
        _raw_joint_state(effort=(0.0, 0.0, -math.inf)),
        _raw_joint_state(nanosec=1_000_000_000),
    ], ids=["short_position", "long_position", "short_velocity", "short_effort", "duplicate_name",
            "empty_name", "nan_position", "inf_velocity", "inf_effort", "nanosec"])
    def test_bad_values_rejected(self, raw):
        with pytest.raises(MessageError) as err:
            decode_joint_state(raw)
        assert err.value.msgtype == JOINT_STATE

    @pytest.mark.parametrize("args", [
        (0.0, ["a", "b"], [1.0]),
        (0.0, ["a"], [1.0], [1.0, 2.0]),
        (0.0, ["a"], [[1.0]]),
        (0.0, ["a"], ["x"]),
        (0.0, [1], [1.0]),
        (0.0, ["a"], [math.nan]),
        (math.nan, ["a"], [1.0]),
    ], ids=["short_position", "long_velocity", "2d_position", "str_position", "int_name", "nan", "nan_stamp"])
    def test_encode_refuses_what_a_peer_would_reject(self, args):
        with pytest.raises(MessageError):
            encode_joint_state(*args)

    def test_invalid_utf8_name(self):
        raw = bytearray(_raw_joint_state(names=("ab", "cd", "ef")))
        raw[raw.index(b"cd")] = 0xFF
        with pytest.raises(MessageError, match="CDR"):
            decode_joint_state(bytes(raw))


# ------------------------------------------------------------------------------- malformed payloads
DECODERS = {POSE_STAMPED: decode_pose_stamped, JOY: decode_joy, JOINT_STATE: decode_joint_state}
VALID = {POSE_STAMPED: _raw_pose(), JOY: _raw_joy(), JOINT_STATE: _raw_joint_state()}


@pytest.mark.parametrize("msgtype", list(DECODERS))
class TestMalformed:
    @pytest.mark.parametrize("payload", [None, "text", 42, [0, 1, 0, 0], np.zeros(8)],
                             ids=["None", "str", "int", "list", "ndarray"])
    def test_not_bytes(self, msgtype, payload):
        with pytest.raises(MessageError, match="payload must be bytes"):
            DECODERS[msgtype](payload)

    def test_every_truncation(self, msgtype):
        valid = VALID[msgtype]
        for n in range(len(valid) - 3):  # up to 3 bytes of trailing padding are legal CDR
            with pytest.raises(MessageError) as err:
                DECODERS[msgtype](valid[:n])
            assert err.value.msgtype == msgtype

    @pytest.mark.parametrize("payload", [b"", b"\x00", b"\x00\x01\x00", b"\x02\x00\x00\x00\x00\x00\x00\x00",
                                         b"\xff" * 64], ids=["empty", "1_byte", "3_bytes", "bad_encap", "ff"])
    def test_junk(self, msgtype, payload):
        with pytest.raises(MessageError):
            DECODERS[msgtype](payload)

    def test_trailing_bytes(self, msgtype):
        with pytest.raises(MessageError):
            DECODERS[msgtype](VALID[msgtype] + bytes(8))

    def test_other_message_types(self, msgtype):
        for other, payload in VALID.items():
            if other != msgtype:
                with pytest.raises(MessageError):
                    DECODERS[msgtype](payload)

    def test_random_corruption_raises_only_message_error(self, msgtype):
        """Bit flips and random bytes: a decode either succeeds with a valid value or raises
        MessageError -- never IndexError, struct.error, UnicodeDecodeError, MemoryError..."""
        rng = random.Random(1234)
        valid = VALID[msgtype]
        for _ in range(500):
            payload = bytearray(valid)
            for _ in range(rng.randint(1, 4)):
                payload[rng.randrange(4, len(payload))] = rng.randrange(256)
            candidates = [bytes(payload), bytes(rng.randrange(256) for _ in range(rng.randrange(40)))]
            for candidate in candidates:
                try:
                    DECODERS[msgtype](candidate)
                except MessageError:
                    pass


def test_message_error_is_an_adaptor_value_error():
    err = MessageError(JOY, "buttons must be 0 or 1")
    assert isinstance(err, AdaptorError) and isinstance(err, ValueError)
    assert (err.msgtype, err.reason, str(err)) == (JOY, "buttons must be 0 or 1",
                                                   "sensor_msgs/msg/Joy: buttons must be 0 or 1")


def test_all_names_exist():
    missing = [name for name in ros_msgs.__all__ if not hasattr(ros_msgs, name)]
    assert not missing and len(set(ros_msgs.__all__)) == len(ros_msgs.__all__)
