"""Tests of ``drivers.realman`` pure layers: protocol (command lines, splitter, guard), feedback
(push decoding), replies, device_codec, codes and config.

The expected lines were captured from the vendor library ``robotic-arm`` 1.1.6 (``libapi_c.so``)
talking to a loopback listener; ``tests/interop/test_robotic_arm_sdk.py`` re-captures them live.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

import drivers.realman as realman
from drivers.realman import device_codec as D
from drivers.realman import protocol as P
from drivers.realman.codes import ArmCurrentStatus, describe_joint_error, describe_system_error
from drivers.realman.config import RealmanConfig
from drivers.realman.feedback import RealmanPush, Rejected, parse_push
from drivers.realman.replies import (
    REPLY_KEYS,
    SET_REPLIES,
    parse_arm_state,
    parse_gripper_state,
    parse_push_config,
    parse_reply,
    parse_set_result,
    parse_software_info,
)

PROPS = settings(derandomize=True, max_examples=300, deadline=None)

# (joint [°], follow, expand [°], trajectory_mode, radio, line the vendor library sent)
SDK_MOVEJ_CANFD = [
    ([1, 0, 20, 30, 0, 20, 20], True, 0, 0, 0, b'{"command":"movej_canfd","joint":[1000,0,20000,30000,0,20000,20000],"follow":true,"expand":0,"trajectory_mode":0,"radio":0}'),
    ([1.0005, -1.0005, 0.0004999, 0.0005, -0.0005, 0.0015, 12.3456789], False, 0, 0, 0, b'{"command":"movej_canfd","joint":[1000,-1000,0,0,0,1,12345],"follow":false,"expand":0,"trajectory_mode":0,"radio":0}'),
    ([179.9999, -0.0006, 0.1, 0.7, 359.9995, -359.9995, 1e-9], True, 1.5, 1, 50, b'{"command":"movej_canfd","joint":[179999,0,100,699,359999,-359999,0],"follow":true,"expand":1500,"trajectory_mode":1,"radio":50}'),
    ([2.0004999, 0.0025, 0.0035, -0.0025, 0, 0, 0], False, -2.25, 2, 999, b'{"command":"movej_canfd","joint":[2000,2,3,-2,0,0,0],"follow":false,"expand":-2250,"trajectory_mode":2,"radio":999}'),
    ([0.0005] * 7, True, 0, 1, 100, b'{"command":"movej_canfd","joint":[0,0,0,0,0,0,0],"follow":true,"expand":0,"trajectory_mode":1,"radio":100}'),
    ([-63.42, -37.9, -153.9, -48.4, 147.493, -166.501563, -29.458], False, 0, 0, 0, b'{"command":"movej_canfd","joint":[-63419,-37900,-153899,-48400,147492,-166501,-29458],"follow":false,"expand":0,"trajectory_mode":0,"radio":0}'),
    ([-147.343315, -158.7, 161.1, 27.757062, -162.148, -163.23, -75.741], True, 0.25, 1, 10, b'{"command":"movej_canfd","joint":[-147343,-158699,161100,27757,-162147,-163229,-75740],"follow":true,"expand":250,"trajectory_mode":1,"radio":10}'),
    ([14.6469, 21.693, -142.9, -45.9, 23.173, -1.290782, 99.802359], False, -3.5, 2, 500, b'{"command":"movej_canfd","joint":[14646,21693,-142899,-45900,23173,-1290,99802],"follow":false,"expand":-3500,"trajectory_mode":2,"radio":500}'),
    ([30.802271, -49.83, 105.977, -150.5322, 9.0707, 82.6003, 39.2], True, 0, 0, 1000, b'{"command":"movej_canfd","joint":[30802,-49830,105976,-150532,9070,82600,39200],"follow":true,"expand":0,"trajectory_mode":0,"radio":1000}'),
    ([-155.2, 160.085194, 70.9, -158.159, 52.966388, -77.545608, 139.3345], True, -3.5, 2, 10, b'{"command":"movej_canfd","joint":[-155199,160085,70900,-158158,52966,-77545,139334],"follow":true,"expand":-3500,"trajectory_mode":2,"radio":10}'),
    ([-171.877346, -52.0, -2.271, 96.564, 85.810817, -39.258107, -150.990732], False, 0, 0, 500, b'{"command":"movej_canfd","joint":[-171877,-52000,-2270,96564,85810,-39258,-150990],"follow":false,"expand":0,"trajectory_mode":0,"radio":500}'),
    ([-36.694933, -142.726646, -157.6, 174.480336, -121.5709, 36.3, -179.916], True, 0, 0, 10, b'{"command":"movej_canfd","joint":[-36694,-142726,-157600,174480,-121570,36299,-179916],"follow":true,"expand":0,"trajectory_mode":0,"radio":10}'),
    ([-7.0578, -149.1, 89.8826, -7.696, 5.88, 162.3548, -127.2], True, -3.5, 2, 1000, b'{"command":"movej_canfd","joint":[-7057,-149100,89882,-7696,5880,162354,-127199],"follow":true,"expand":-3500,"trajectory_mode":2,"radio":1000}'),
]

SDK_OTHER = [
    (lambda: P.movej_follow([1.0005, 2, 3, 4, 5, 6, 7]), b'{"command":"movej_follow","joint":[1000,2000,3000,4000,5000,6000,7000]}'),
    (lambda: P.set_arm_power(True), b'{"command":"set_arm_power","arm_power":1}'),
    (lambda: P.set_arm_power(False), b'{"command":"set_arm_power","arm_power":0}'),
    (lambda: P.set_arm_emergency_stop(True), b'{"command":"set_arm_emergency_stop","emergency_stop":1}'),
    (lambda: P.set_arm_emergency_stop(False), b'{"command":"set_arm_emergency_stop","emergency_stop":0}'),
    (lambda: P.set_gripper_position(500), b'{"command":"set_gripper_position","position":500,"block":false}'),
    (lambda: P.set_gripper_position(1000, block=True), b'{"command":"set_gripper_position","position":1000,"block":true}'),
    (lambda: P.simple_command("set_arm_stop"), b'{"command":"set_arm_stop"}'),
    (lambda: P.simple_command("clear_system_err"), b'{"command":"clear_system_err"}'),
    (lambda: P.simple_command("get_current_arm_state"), b'{"command":"get_current_arm_state"}'),
    (lambda: P.simple_command("get_arm_software_info"), b'{"command":"get_arm_software_info"}'),
    (lambda: P.get_realtime_push(), b'{"command":"get_realtime_push"}'),
    (
        lambda: P.set_realtime_push(2, 9123, "127.0.0.1", True, {"joint_speed": True, "lift_state": False, "arm_current_status": True}),
        b'{"command":"set_realtime_push","enable":true,"cycle":2,"port":9123,"ip":"127.0.0.1","custom":{"joint_speed":true,"lift_state":false,"arm_current_status":true}}',
    ),
    (lambda: P.set_realtime_push(1, 9123, "127.0.0.1"), b'{"command":"set_realtime_push","enable":true,"cycle":1,"port":9123,"ip":"127.0.0.1"}'),
    (
        lambda: P.set_realtime_push(200, 8089, "192.168.1.100", False, {k: False for k in ("joint_speed", "lift_state", "expand_state", "arm_current_status", "aloha_state", "hand")}),
        b'{"command":"set_realtime_push","enable":false,"cycle":200,"port":8089,"ip":"192.168.1.100","custom":{"joint_speed":false,"lift_state":false,"expand_state":false,"arm_current_status":false,"aloha_state":false,"hand":false}}',
    ),
    (
        lambda: P.set_realtime_push(1, 8089, "127.0.0.1", True, {k: True for k in P.PUSH_CUSTOM_KEYS}),
        b'{"command":"set_realtime_push","enable":true,"cycle":1,"port":8089,"ip":"127.0.0.1","custom":{"joint_speed":true,"lift_state":true,"expand_state":true,"arm_current_status":true,"aloha_state":true,"hand":true,"rm_plus_base":true,"rm_plus_state":true}}',
    ),
]

# A push the vendor library decodes with errCode 0 (the 4th-generation layout).
VALID_PUSH = (
    b'{"state":"realtime_arm_joint_state","joint_status":{"joint_position":[1000,-2000,3000,4000,5000,6000,7000],'
    b'"joint_current":[100,200,300,400,500,600,700],"joint_en_flag":[1,1,1,1,1,1,1],"joint_err_code":[0,0,0,0,0,0,16384],'
    b'"joint_speed":[10,20,30,40,50,60,70],"joint_temperature":[30000,30000,30000,30000,30000,30000,30000],'
    b'"joint_voltage":[24000,24000,24000,24000,24000,24000,24000]},"waypoint":{"position":[100000,200000,300000],'
    b'"euler":[1000,2000,3000],"quat":[1000000,0,0,0]},"err":[4105,0],"arm_current_status":"move_through_joint"}'
)


class TestCommandLines:
    @pytest.mark.parametrize("joint, follow, expand, mode, radio, line", SDK_MOVEJ_CANFD)
    def test_movej_canfd_equals_vendor_library_bytes(self, joint, follow, expand, mode, radio, line):
        assert P.movej_canfd(joint, follow, expand, mode, radio) == line + b"\r\n"

    @pytest.mark.parametrize("build, line", SDK_OTHER)
    def test_other_commands_equal_vendor_library_bytes(self, build, line):
        assert build() == line + b"\r\n"

    def test_builders_refuse_bad_arguments(self):
        for bad in (lambda: P.movej_canfd([], True), lambda: P.movej_canfd([0] * 8, True),
                    lambda: P.movej_canfd([math.nan] * 7, True), lambda: P.movej_canfd([1e7] * 7, True),
                    lambda: P.movej_canfd([0] * 7, True, trajectory_mode=3), lambda: P.movej_canfd([0] * 7, True, radio=1001),
                    lambda: P.set_realtime_push(0, 8089, "127.0.0.1"), lambda: P.set_realtime_push(1, 0, "127.0.0.1"),
                    lambda: P.set_realtime_push(1, 8089, "localhost"), lambda: P.set_realtime_push(1, 8089, "1.2.3.4", True, {"x": True}),
                    lambda: P.set_gripper_position(0), lambda: P.set_gripper_position(1001), lambda: P.simple_command("reboot")):
            with pytest.raises(ValueError):
                bad()

    @PROPS
    @given(st.lists(st.floats(-400.0, 400.0, allow_nan=False), min_size=1, max_size=7), st.booleans())
    def test_movej_canfd_is_one_json_line_the_device_decodes(self, joint_deg, follow):
        line = P.movej_canfd(joint_deg, follow)
        assert line.endswith(b"\r\n") and line.count(b"\n") == 1
        frame = D.parse_movej_canfd(D.parse_command(line[:-2]), len(joint_deg))
        assert not isinstance(frame, Rejected)
        assert frame.follow is follow
        for sent, wanted in zip(frame.joint_deg, joint_deg, strict=True):
            # truncation toward zero after float32 rounding: never more than 0.001° off, never outward
            assert abs(sent) <= abs(wanted) + 1e-4 * max(1.0, abs(wanted)) and abs(sent - wanted) < 1e-3 + 1e-4 * abs(wanted)


class TestLineSplitter:
    def test_partial_and_multiple_lines_per_read(self):
        s = P.LineSplitter()
        assert s.feed(b'{"a":1}\r\n{"b"') == [b'{"a":1}']
        assert s.feed(b':2}\r\n\r\n{"c":3}\n{"d"') == [b'{"b":2}', b'{"c":3}']
        assert s.pending_bytes == 4

    def test_overlong_line_is_dropped_and_the_next_one_kept(self):
        s = P.LineSplitter(max_line_bytes=100)
        out = s.feed(b"x" * 70) + s.feed(b"y" * 70) + s.feed(b"z" * 1000)
        assert out == [] and s.pending_bytes == 0
        assert s.feed(b"tail\r\nok\r\n") == [b"ok"]
        assert s.overflows == 1
        assert s.feed(b"w" * 200 + b"\r\nfine\r\n") == [b"fine"] and s.overflows == 2

    @PROPS
    @given(st.lists(st.binary(max_size=60).map(lambda b: b.replace(b"\n", b"").rstrip(b"\r")), max_size=30), st.data())
    def test_any_chunking_yields_the_same_lines(self, lines, data):
        stream = b"".join(line + b"\r\n" for line in lines)
        cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=20)))
        s, out, last = P.LineSplitter(max_line_bytes=64), [], 0
        for cut in cuts + [len(stream)]:
            out += s.feed(stream[last:cut])
            last = cut
        assert out == [line for line in lines if line]
        assert s.pending_bytes == 0

    @PROPS
    @given(st.lists(st.binary(max_size=300), max_size=40))
    def test_memory_is_bounded_for_any_input(self, chunks):
        s = P.LineSplitter(max_line_bytes=128)
        for chunk in chunks:
            for line in s.feed(chunk):
                assert 0 < len(line) <= 128 and b"\n" not in line
            assert s.pending_bytes <= 128


class TestGuard:
    def test_step_and_speed_limits(self):
        ok = P.check_passthrough_step([0, 0], [1.0, -0.5], 0.01)
        assert ok.ok and ok.joint_index == 0 and ok.speed_deg_s == pytest.approx(100.0)
        step = P.check_passthrough_step([0, 0], [0, 10.5], None)
        assert not step.ok and step.limit == "step" and step.joint_index == 1 and "10.500°" in step.reason
        speed = P.check_passthrough_step([0, 0], [2.0, 0], 0.01)
        assert not speed.ok and speed.limit == "speed" and speed.speed_deg_s == pytest.approx(200.0)
        assert not P.check_passthrough_step([0], [0.1], 0.0).ok
        assert not P.check_passthrough_step([0], [math.nan], 0.01).ok

    @PROPS
    @given(
        st.lists(st.tuples(st.floats(-180, 180), st.floats(-20, 20)), min_size=1, max_size=7),
        st.one_of(st.none(), st.floats(1e-4, 0.1)),
    )
    def test_accepted_frames_obey_both_rules(self, pairs, dt_s):
        prev = [a for a, _ in pairs]
        new = [a + d for a, d in pairs]
        check = P.check_passthrough_step(prev, new, dt_s)
        worst = max(abs(b - a) for a, b in zip(prev, new))
        assert check.step_deg == pytest.approx(worst)
        obeys = worst <= P.PASSTHROUGH_MAX_STEP_DEG and (dt_s is None or worst / dt_s <= P.PASSTHROUGH_MAX_SPEED_DEG_S)
        assert check.ok is obeys

    def test_period_estimator_smooths_and_resets_on_gaps(self):
        est = P.PeriodEstimator(alpha=0.5, reset_gap_s=0.1)
        assert est.update(0.0) is None and est.period_s is None
        assert est.update(0.005) == pytest.approx(0.005) and est.period_s == pytest.approx(0.005)
        est.update(0.0075)
        assert est.period_s == pytest.approx(0.00375)
        assert est.update(1.0) is None and est.period_s is None
        # After a gap, a burst (frames queued behind a stall) neither starts nor drags the
        # estimate: intervals under the controller's fastest period, 2 ms, are not averaged.
        for t in (1.0011, 1.0025, 1.0041):
            assert est.update(t) is not None
        assert est.period_s is None
        est.update(1.0091)
        assert est.period_s == pytest.approx(0.005)
        est.update(1.0106)
        assert est.period_s == pytest.approx(0.005)


class TestPush:
    def test_valid_push_decodes_to_si(self):
        push = parse_push(VALID_PUSH, 7)
        assert isinstance(push, RealmanPush)
        np.testing.assert_allclose(np.degrees(push.position_rad), [1, -2, 3, 4, 5, 6, 7])
        np.testing.assert_allclose(np.degrees(push.velocity_rad_s), [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
        np.testing.assert_allclose(push.current_a, np.arange(1, 8) * 1e-4)
        np.testing.assert_allclose(push.tcp_position_m, [0.1, 0.2, 0.3])
        np.testing.assert_allclose(push.tcp_euler_rad, [1, 2, 3])
        assert push.all_enabled and push.joint_err_codes[6] == 0x4000 and push.system_errors == (0x1009,)
        assert push.arm_status is ArmCurrentStatus.MOVE_THROUGH_JOINT
        assert not push.position_rad.flags.writeable

    def test_third_generation_error_fields(self):
        obj = json.loads(VALID_PUSH)
        del obj["err"]
        obj.update(arm_err=4097, sys_err=0)
        assert parse_push(json.dumps(obj).encode(), 7).system_errors == (0x1001,)

    @pytest.mark.parametrize(
        "mutate, reason",
        [
            (lambda o: o.pop("joint_status"), "joint_status"),
            (lambda o: o["joint_status"]["joint_position"].pop(), "7 values"),
            (lambda o: o["joint_status"]["joint_position"].__setitem__(0, "1"), "not a number"),
            (lambda o: o["joint_status"]["joint_position"].__setitem__(0, 10**9), "not a number in"),
            (lambda o: o["joint_status"]["joint_speed"].__setitem__(0, True), "not a number"),
            (lambda o: o["joint_status"]["joint_en_flag"].__setitem__(0, 2), "joint_en_flag"),
            (lambda o: o["joint_status"]["joint_err_code"].__setitem__(0, -1), "joint_err_code"),
            (lambda o: o.__setitem__("err", [1.5]), "err"),
            (lambda o: o.__setitem__("arm_current_status", "dancing"), "arm_current_status"),
            (lambda o: o.__setitem__("state", "something_else"), "not a state push"),
            (lambda o: o["waypoint"]["quat"].append(0), "waypoint"),
        ],
    )
    def test_malformed_push_is_rejected_with_a_reason(self, mutate, reason):
        obj = json.loads(VALID_PUSH)
        mutate(obj)
        result = parse_push(json.dumps(obj).encode(), 7)
        assert isinstance(result, Rejected) and reason in result.reason

    @pytest.mark.parametrize(
        "payload",
        [b"", b"\xff\xfe", b"[1,2]", b"{", b'{"joint_status": NaN}', b"1e999", b"[" * 100_000, b'{"a":' + b"9" * 5000 + b"}", VALID_PUSH[:200]],
    )
    def test_garbage_is_rejected(self, payload):
        assert isinstance(parse_push(payload, 7), Rejected)

    def test_nan_and_infinity_never_pass(self):
        for literal in (b"NaN", b"Infinity", b"-Infinity", b"1e400"):
            assert isinstance(parse_push(VALID_PUSH.replace(b"[1000,-2000", b"[" + literal + b",-2000"), 7), Rejected)

    @PROPS
    @given(st.binary(max_size=400))
    def test_random_bytes_never_raise(self, payload):
        assert isinstance(parse_push(payload, 7), Rejected | RealmanPush)
        assert isinstance(parse_reply(payload), Rejected | realman.Reply)
        assert isinstance(D.parse_command(payload), Rejected | D.Command)

    @PROPS
    @given(st.lists(st.tuples(st.integers(0, len(VALID_PUSH) - 1), st.binary(min_size=0, max_size=3)), min_size=1, max_size=4))
    def test_mutated_valid_push_never_yields_bad_values(self, edits):
        payload = bytearray(VALID_PUSH)
        for pos, repl in edits:
            payload[pos : pos + 1] = repl
        result = parse_push(bytes(payload), 7)
        if isinstance(result, RealmanPush):
            for arr in (result.position_rad, result.velocity_rad_s, result.current_a, result.temperature_c,
                        result.voltage_v, result.tcp_position_m, result.tcp_euler_rad, result.tcp_quat_wxyz):
                if arr is not None:
                    assert np.all(np.isfinite(arr))
            assert np.all(np.abs(result.position_rad) <= math.radians(720.0))
            assert all(0 <= c <= 0xFFFF for c in result.joint_err_codes + result.system_errors)

    @PROPS
    @given(
        st.lists(st.floats(-6.28, 6.28), min_size=7, max_size=7),
        st.lists(st.floats(-3.0, 3.0), min_size=7, max_size=7),
        st.lists(st.booleans(), min_size=7, max_size=7),
        st.lists(st.integers(0, 0xFFFF), min_size=7, max_size=7),
        st.sampled_from(list(ArmCurrentStatus)),
    )
    def test_device_encoding_round_trips(self, q, qd, en, codes, status):
        push = RealmanPush(np.array(q), tuple(en), tuple(codes), (0x1002,), velocity_rad_s=np.array(qd),
                           current_a=np.full(7, 1.5), arm_status=status, tcp_position_m=np.array([0.1, -0.2, 0.3]),
                           tcp_euler_rad=np.array([0.1, 0.2, -3.1]), tcp_quat_wxyz=np.array([1.0, 0, 0, 0]))
        back = parse_push(D.encode_push(push), 7)
        assert isinstance(back, RealmanPush)
        np.testing.assert_allclose(back.position_rad, q, atol=math.radians(0.0005) + 1e-12)
        np.testing.assert_allclose(back.velocity_rad_s, qd, atol=math.radians(0.005) + 1e-12)
        assert back.enabled == tuple(en) and back.joint_err_codes == tuple(codes) and back.arm_status is status
        assert back.system_errors == (0x1002,)


class TestReplies:
    def test_reply_key_is_state_else_command(self):
        assert parse_reply(b'{"state":"current_arm_state","arm_state":{}}').key == "current_arm_state"
        assert parse_reply(b'{"command":"set_gripper","state":true}').key == "set_gripper"
        assert isinstance(parse_reply(b'{"state":1}'), Rejected)

    def test_set_results(self):
        for command, (key, field) in SET_REPLIES.items():
            reply = parse_reply(D.set_reply(command, True)[:-2])
            assert reply.key == key == REPLY_KEYS[command] and parse_set_result(reply, field) is True
        assert parse_set_result(parse_reply(b'{"command":"set_arm_power","arm_power":false}'), "arm_power") is False
        assert isinstance(parse_set_result(parse_reply(b'{"command":"set_arm_power"}'), "arm_power"), Rejected)

    def test_software_info_and_dof(self):
        info = parse_software_info(parse_reply(D.configuration_reply("get_arm_software_info", "RM75-B", _limits(7))[:-2]))
        assert info.product_version == "RM75-B" and info.dof == 7 and info.controller_version == "4.0"
        assert isinstance(parse_software_info(parse_reply(b'{"state":"arm_software_info"}')), Rejected)

    def test_arm_state_gripper_and_push_config(self):
        reply = parse_reply(b'{"state":"current_arm_state","arm_state":{"joint":[1000,0,0,0,0,0,-90000],"pose":[100000,0,500000,0,0,3142],"err":[0]}}')
        state = parse_arm_state(reply, 7)
        assert state.position_rad[6] == pytest.approx(-math.pi / 2) and state.tcp_position_m[2] == pytest.approx(0.5)
        assert isinstance(parse_arm_state(reply, 6), Rejected)
        grip = parse_gripper_state(parse_reply(b'{"state":"get_gripper_state","enable":true,"status":1,"error":0,"mode":1,"current_force":0,"temperature":30,"actpos":500}'))
        assert grip.enabled and grip.position == 500
        assert isinstance(parse_gripper_state(parse_reply(b'{"state":"get_gripper_state","enable":true}')), Rejected)
        cfg = parse_push_config({"cycle": 2, "enable": True, "port": 9000, "ip": "127.0.0.1", "custom": {"joint_speed": True}})
        assert cfg.cycle == 2 and cfg.custom["joint_speed"] is True
        assert isinstance(parse_push_config({"cycle": 0, "enable": True, "port": 9000, "ip": "x"}), Rejected)

    def test_device_side_command_decoding(self):
        bad = [b'{"command":"movej_canfd","joint":[0,0,0,0,0,0,0],"follow":1}', b'{"command":"movej_canfd","joint":[0.5,0,0,0,0,0,0],"follow":true}',
               b'{"command":"movej_canfd","joint":[0,0,0,0,0,0],"follow":true}', b'{"command":"movej_canfd","joint":[0,0,0,0,0,0,0],"follow":true,"trajectory_mode":true}']
        for line in bad:
            assert isinstance(D.parse_movej_canfd(D.parse_command(line), 7), Rejected)
        assert D.parse_gripper_command(D.parse_command(P.set_gripper_position(7)[:-2])) == (7, False)
        assert isinstance(D.parse_flag(D.parse_command(b'{"command":"set_arm_power","arm_power":2}'), "arm_power"), Rejected)


class TestCodesAndConfig:
    def test_error_descriptions(self):
        assert describe_system_error(0x1009) == "0x1009 speed out of limit"
        assert "unknown" in describe_system_error(0x7777)
        assert describe_joint_error(0x4001) == ("FOC error", "position command step warning")
        assert describe_joint_error(0) == ()

    def test_config_defaults_and_validation(self):
        cfg = RealmanConfig()
        assert (cfg.port, cfg.udp_port, cfg.push_cycle, cfg.push_target_ip) == (8080, 8089, 1, "127.0.0.1")
        assert RealmanConfig(connect_timeout_s=2).connect_timeout_s == 2.0  # int accepted for float
        for bad in ({"push_period_ms": 7}, {"port": "8080"}, {"unknown": 1}, {"reconnect_backoff_initial_s": 3.0},
                    {"udp_bind_host": "0.0.0.0"}, {"push_ip": "host"}, {"trajectory_mode": 1, "radio": 500}, {"guard_margin": 1.5}):
            with pytest.raises(ValidationError):
                RealmanConfig(**bad)
        assert RealmanConfig(udp_bind_host="0.0.0.0", push_ip="192.168.1.10").push_target_ip == "192.168.1.10"

    def test_all_names_exist(self):
        missing = [name for name in realman.__all__ if not hasattr(realman, name)]
        assert not missing and len(set(realman.__all__)) == len(realman.__all__)


def _limits(n: int):
    from drivers import JointLimits

    return JointLimits(-np.ones(n), np.ones(n), np.ones(n), np.ones(n), np.ones(n))
