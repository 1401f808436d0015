"""Tests for safety.geometry: capsule clearances (numba kernel against Pinocchio + coal and against
closed-form segment distances), the proximity and singularity speed scales (slow, halt, and
always free to move away), and the workspace box."""

from __future__ import annotations

import math

import coal
import numpy as np
import pinocchio as pin
import pytest
from pydantic import ValidationError

from drivers import ModelError
from drivers.description import PinocchioArm
from safety.geometry import (
    DEFAULT_RADIUS_M,
    PairKind,
    ProximityConfig,
    ProximityMonitor,
    ScaleReason,
    SingularityMonitor,
    WorkspaceBox,
    proximity_scale,
    segment_distance,
)

ROBOTS = ("piper", "realman", "aloha")
LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def _home(robot) -> np.ndarray:
    return np.array(robot.config.home_rad, dtype=float)


def _both(q_left, q_right) -> dict[str, np.ndarray]:
    return {"left": np.asarray(q_left, dtype=float), "right": np.asarray(q_right, dtype=float)}


@pytest.fixture(scope="module")
def monitors(robots) -> dict[str, ProximityMonitor]:
    return {name: ProximityMonitor(r.description, home_rad=_home(r)) for name, r in robots.items()}


# ---------------------------------------------------------------------------------------------
# Capsule distances
class TestSegmentDistance:
    CASES = [
        # (p0, p1, q0, q1, distance): closed forms
        ((-1, 0, 0), (1, 0, 0), (0, -1, 0.3), (0, 1, 0.3), 0.3),  # skew, perpendicular, interiors
        ((0, 0, 0), (1, 0, 0), (0.2, 0.5, 0), (0.8, 0.5, 0), 0.5),  # parallel, overlapping
        ((0, 0, 0), (1, 0, 0), (1.5, 0, 0), (2.5, 0, 0), 0.5),  # collinear, disjoint
        ((0, 0, 0), (1, 0, 0), (2, 1, 0), (3, 2, 0), math.sqrt(2)),  # endpoint to endpoint
        ((0, 0, 0), (1, 0, 0), (0.5, 0.4, 0), (0.5, 2, 0), 0.4),  # endpoint to interior
        ((0, 0, 0), (0, 0, 0), (3, 4, -1), (3, 4, 1), 5.0),  # a point and a segment
        ((0, 0, 0), (1, 1, 1), (0, 0, 0), (1, 1, 1), 0.0),  # identical
    ]

    @pytest.mark.parametrize(("p0", "p1", "q0", "q1", "expected"), CASES)
    def test_kernel_and_coal_capsules_match_closed_forms(self, p0, p1, q0, q1, expected):
        p0, p1, q0, q1 = (np.array(v, dtype=float) for v in (p0, p1, q0, q1))
        assert segment_distance(p0, p1, q0, q1) == pytest.approx(expected, abs=1e-12)
        assert segment_distance(q1, q0, p1, p0) == pytest.approx(expected, abs=1e-12)
        if expected > 0.05 and np.linalg.norm(p1 - p0) > 0 and np.linalg.norm(q1 - q0) > 0:
            r1, r2 = 0.02, 0.015
            assert _coal_capsule_distance(p0, p1, r1, q0, q1, r2) == pytest.approx(expected - r1 - r2, abs=1e-6)

    def test_random_segments_agree_with_coal_and_dense_sampling(self):
        rng = np.random.default_rng(7)
        for _ in range(200):
            p0, p1, q0, q1 = rng.uniform(-0.3, 0.3, (4, 3))
            d = segment_distance(p0, p1, q0, q1)
            s = np.linspace(0, 1, 401)
            a = p0 + s[:, None] * (p1 - p0)
            b = q0 + s[:, None] * (q1 - q0)
            dense = np.linalg.norm(a[:, None] - b[None], axis=2).min()
            assert d <= dense + 1e-12 and dense - d < 2e-3
            if d > 0.05:
                assert _coal_capsule_distance(p0, p1, 0.02, q0, q1, 0.02) == pytest.approx(d - 0.04, abs=1e-6)


def _coal_capsule_distance(p0, p1, r1, q0, q1, r2) -> float:
    def capsule(a, b, r):
        axis = b - a
        rot = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), axis / np.linalg.norm(axis)).matrix()
        return coal.Capsule(r, float(np.linalg.norm(axis))), coal.Transform3s(rot, 0.5 * (a + b))

    (g1, t1), (g2, t2) = capsule(p0, p1, r1), capsule(q0, q1, r2)
    result = coal.DistanceResult()
    return coal.distance(g1, t1, g2, t2, coal.DistanceRequest(), result)


class TestCapsuleModel:
    @pytest.mark.parametrize("name", ROBOTS)
    def test_numba_matches_pinocchio_coal(self, robots, monitors, name):
        model = monitors[name].model
        lim = robots[name].arm_specs["left"].limits
        rng = np.random.default_rng(3)
        for _ in range(100):
            q = _both(rng.uniform(lim.position_min_rad, lim.position_max_rad),
                      rng.uniform(lim.position_min_rad, lim.position_max_rad))
            np.testing.assert_allclose(model.clearances(q), model.coal_clearances(q), atol=1e-9)

    @pytest.mark.parametrize("name", ROBOTS)
    def test_capsules_follow_the_chain_and_skip_zero_length_segments(self, robots, monitors, name):
        model = monitors[name].model
        for arm in ("left", "right"):
            caps = [c for c in model.capsules if c.arm == arm]
            radius = DEFAULT_RADIUS_M[robots[name].description.name]
            assert all(c.length_m > 1e-6 and c.radius_m == radius for c in caps)
            assert [c.point_index for c in caps] == sorted(c.point_index for c in caps)
        n_caps = {"piper": 5, "realman": 5, "aloha": 7}[name]  # coincident joint origins give no capsule
        assert len(model.capsules) == 2 * n_caps

    @pytest.mark.parametrize("name", ROBOTS)
    def test_excluded_pairs_are_the_ones_touching_at_home(self, robots, monitors, name):
        mon = monitors[name]
        home = _home(robots[name])
        for pair in mon.model.excluded_pairs:
            assert pair.kind is not PairKind.INTER_ARM
        clear = mon.distances(_both(home, home))
        assert clear.min_clearance_m >= mon.config.slow_distance_m
        kinds = {p.kind for p in mon.model.pairs}
        assert kinds == {PairKind.INTER_ARM, PairKind.SELF, PairKind.TABLE}


# ---------------------------------------------------------------------------------------------
# Proximity
class TestProximity:
    def test_home_clearances_are_plausible(self, robots, monitors):
        for name, robot in robots.items():
            home = _home(robot)
            report = monitors[name].distances(_both(home, home))
            assert 0.05 < report.min_clearance_m < 0.6
            assert report.pair_clearance_m.flags.writeable is False
            assert set(report.tcp_position_m) == {"left", "right"}
        piper = monitors["piper"].distances(_both(_home(robots["piper"]), _home(robots["piper"])))
        # bases 0.6 m apart, both arms in their vertical planes: 0.6 m minus two radii of 0.04 m
        assert piper.inter_arm_clearance_m == pytest.approx(0.6 - 2 * 0.04, abs=1e-9)
        aloha = monitors["aloha"].distances(_both(_home(robots["aloha"]), _home(robots["aloha"])))
        tcp_gap = np.linalg.norm(aloha.tcp_position_m["left"] - aloha.tcp_position_m["right"])
        assert aloha.inter_arm_clearance_m == pytest.approx(tcp_gap - 2 * 0.04, abs=1e-9)  # gripper to gripper

    @staticmethod
    def _swing(home: np.ndarray, t: float) -> dict[str, np.ndarray]:
        """PIPER: both arms turn J1 toward each other (left -t, right +t) [rad]."""
        left, right = home.copy(), home.copy()
        left[0], right[0] = -t, t
        return _both(left, right)

    def test_arms_swung_toward_each_other_slow_then_halt(self, robots, monitors):
        mon = monitors["piper"]
        home = _home(robots["piper"])
        ts, clear = [], []
        for t in np.arange(0.0, 1.6, 0.01):
            ts.append(t)
            clear.append(mon.distances(self._swing(home, t)).inter_arm_clearance_m)
            if clear[-1] <= mon.config.stop_distance_m:
                break
        assert np.all(np.diff(clear) < 0), "clearance decreases monotonically as the arms swing in"
        assert clear[0] > 0.5 and clear[-1] <= mon.config.stop_distance_m
        first_halt = None
        for t0, t1, d1 in zip(ts[:-1], ts[1:], clear[1:]):
            decision = mon.speed_scale(self._swing(home, t0), self._swing(home, t1))
            for arm in ("left", "right"):
                dec = decision[arm]
                assert 0.0 <= dec.scale <= 1.0
                if d1 >= mon.config.slow_distance_m:
                    assert dec.scale == 1.0 and dec.reason is ScaleReason.NONE
                elif d1 > mon.config.stop_distance_m:
                    assert 0.0 < dec.scale < 1.0 and dec.reason is ScaleReason.DECELERATE_FOR_COLLISION
                    assert dec.value <= d1 + 1e-12 and dec.detail
                else:
                    assert dec.halt and dec.scale == 0.0 and dec.reason is ScaleReason.HALT_FOR_COLLISION
                    first_halt = t1 if first_halt is None else first_halt
        assert first_halt is not None

    def test_closed_loop_never_enters_the_stop_band(self, robots, monitors):
        mon = monitors["piper"]
        home = _home(robots["piper"])
        t = 0.0
        for _ in range(400):
            decision = mon.speed_scale(self._swing(home, t), self._swing(home, t + 0.01))
            t += 0.01 * min(decision["left"].scale, decision["right"].scale)
        final = mon.distances(self._swing(home, t)).inter_arm_clearance_m
        assert mon.config.stop_distance_m < final < mon.config.slow_distance_m

    @pytest.mark.parametrize("name", ROBOTS)
    def test_the_demo_square_is_not_slowed(self, robots, monitors, name):
        robot = robots[name]
        paths = {arm: _square(robot.description.pinocchio_arm(arm), _home(robot)) for arm in ("left", "right")}
        for i in range(len(paths["left"]) - 1):
            now = {a: p[i] for a, p in paths.items()}
            nxt = {a: p[i + 1] for a, p in paths.items()}
            assert all(d.scale == 1.0 for d in monitors[name].speed_scale(now, nxt).values())

    def test_moving_away_is_allowed_even_when_close(self, robots, monitors):
        mon = monitors["piper"]
        home = _home(robots["piper"])
        ts = np.arange(0.0, 1.6, 0.01)
        t_close = next(t for t in ts if mon.distances(self._swing(home, t)).inter_arm_clearance_m <= 0.005)
        back = mon.speed_scale(self._swing(home, t_close), self._swing(home, t_close - 0.01))
        assert all(d.scale == 1.0 and not d.halt for d in back.values())
        # one arm retreats while the other pushes in: only the pushing arm is stopped
        now = self._swing(home, t_close)
        nxt = _both(now["left"] - [0.01, 0, 0, 0, 0, 0], now["right"] - [0.01, 0, 0, 0, 0, 0])
        decision = mon.speed_scale(now, nxt)
        assert decision["left"].halt and decision["right"].scale == 1.0

    def test_folded_arm_is_a_self_collision(self, robots, monitors):
        mon = monitors["piper"]
        home = _home(robots["piper"])
        folded = np.array([0.0, 0.09, -0.02, 0.0, 0.48, 0.0])  # upper arm up, forearm folded down onto it
        steps = [home + s * (folded - home) for s in np.linspace(0.0, 1.0, 101)]
        self_pairs = [k for k, p in enumerate(mon.model.pairs) if p.kind is PairKind.SELF and mon.model.pair_arms[0, k]]
        along = [mon.distances(_both(q, home)).pair_clearance_m[self_pairs].min() for q in steps]
        assert np.all(np.diff(along) < 0)
        report = mon.distances(_both(steps[-1], home))
        assert report.closest_kind is PairKind.SELF and report.min_clearance_m < 0
        assert report.closest_pair == ("left/base_link", "left/link5")  # the wrist against the base column
        halted = [mon.speed_scale(_both(a, home), _both(b, home)) for a, b in zip(steps[:-1], steps[1:])]
        first = next(i for i, d in enumerate(halted) if d["left"].halt)
        assert halted[first]["left"].reason is ScaleReason.HALT_FOR_COLLISION
        assert "self" in halted[first]["left"].detail
        assert not any(d["right"].halt for d in halted)  # the other arm is not involved
        assert mon.speed_scale(_both(steps[first + 1], home), _both(steps[first], home))["left"].scale == 1.0

    def test_tool_below_the_table_top_halts(self, robots, monitors):
        mon = monitors["piper"]
        home = _home(robots["piper"])
        down = home.copy()
        down[1] = 2.6  # shoulder forward and down: the tool reaches under z = 0
        steps = [home + s * (down - home) for s in np.linspace(0.0, 1.0, 101)]
        assert mon.distances(_both(steps[-1], home)).closest_kind is PairKind.TABLE
        decisions = [mon.speed_scale(_both(a, home), _both(b, home))["left"] for a, b in zip(steps[:-1], steps[1:])]
        first = next(i for i, d in enumerate(decisions) if d.halt)
        assert "table" in decisions[first].detail
        assert mon.distances(_both(steps[first], home)).min_clearance_m > mon.config.stop_distance_m

    def test_coal_backend_decides_like_numba(self, robots, monitors):
        robot = robots["aloha"]
        home = _home(robot)
        ref = ProximityMonitor(robot.description, home_rad=home, backend="coal")
        rng = np.random.default_rng(11)
        for _ in range(30):
            now = _both(home + rng.normal(0, 0.3, 6), home + rng.normal(0, 0.3, 6))
            nxt = {a: q + rng.normal(0, 0.02, 6) for a, q in now.items()}
            a, b = monitors["aloha"].speed_scale(now, nxt), ref.speed_scale(now, nxt)
            for arm in a:
                assert a[arm].scale == pytest.approx(b[arm].scale, abs=1e-9) and a[arm].halt == b[arm].halt

    def test_scale_law(self):
        slow, stop = 0.05, 0.01
        assert proximity_scale(slow, slow, stop) == pytest.approx(1.0)
        assert proximity_scale(0.2, slow, stop) == 1.0
        assert proximity_scale(stop, slow, stop) == 0.0 and proximity_scale(-0.1, slow, stop) == 0.0
        d = np.linspace(stop, slow, 200)
        s = np.array([proximity_scale(x, slow, stop) for x in d])
        assert np.all(np.diff(s) > 0) and s[0] == pytest.approx(0.0) and s[-1] == pytest.approx(1.0)

    def test_non_finite_positions_halt(self, robots, monitors):
        home = _home(robots["piper"])
        bad = home.copy()
        bad[2] = np.nan
        assert all(d.halt for d in monitors["piper"].speed_scale(_both(home, home), _both(bad, home)).values())
        assert SingularityMonitor(robots["piper"].description).speed_scale("left", home, bad).halt
        assert WorkspaceBox((0, 0, 0), (1, 1, 1)).decide(np.full(3, 0.5), np.array([0.5, np.nan, 0.5])).halt

    def test_errors(self, robots, monitors):
        with pytest.raises(ValidationError, match="stop_distance_m < slow_distance_m"):
            ProximityConfig(slow_distance_m=0.01, stop_distance_m=0.02)
        with pytest.raises(ValidationError, match="unknown description"):
            ProximityConfig(radius_m={"ur5": 0.05})
        with pytest.raises(ValidationError, match="expected a finite value"):
            ProximityConfig(radius_m={"piper": -0.01})
        assert ProximityConfig(slow_distance_m=1, stop_distance_m=0).slow_distance_m == 1.0  # int accepted
        with pytest.raises(ModelError, match="no capsule radius"):
            ProximityMonitor(robots["piper"].description, radius_m=0.0)
        with pytest.raises(ValueError, match="backend"):
            ProximityMonitor(robots["piper"].description, backend="fcl")  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="expected 6 joint positions"):
            monitors["piper"].model.coal_clearances(_both(np.zeros(5), np.zeros(6)))

    def test_config_radius_and_table_are_used(self, robots):
        desc = robots["piper"].description
        home = _home(robots["piper"])
        mon = ProximityMonitor(desc, ProximityConfig(radius_m={"piper": 0.05}, table_z_m=None), home_rad=home)
        assert mon.radius_m == 0.05 and PairKind.TABLE not in {p.kind for p in mon.model.pairs}
        assert mon.distances(_both(home, home)).inter_arm_clearance_m == pytest.approx(0.5, abs=1e-9)
        assert ProximityMonitor(desc, radius_m=0.03, home_rad=home).radius_m == 0.03


# ---------------------------------------------------------------------------------------------
# Singularity
def _kappa_reference(arm: PinocchioArm, q: np.ndarray, length_m: float) -> float:
    data = arm.model.createData()
    J = pin.computeFrameJacobian(arm.model, data, q, arm.tcp_frame_id, LWA).copy()
    J[3:] *= length_m
    s = np.linalg.svd(J, compute_uv=False)  # six values, also for the 6 x 7 Jacobian
    return float(s[0] / s[-1])


class TestSingularity:
    @pytest.mark.parametrize("name", ROBOTS)
    def test_kernel_matches_pinocchio_svd(self, robots, name):
        desc = robots[name].description
        mon = SingularityMonitor(desc)
        lim = robots[name].arm_specs["left"].limits
        rng = np.random.default_rng(5)
        for arm in ("left", "right"):
            for _ in range(50):
                q = rng.uniform(lim.position_min_rad, lim.position_max_rad)
                ref = _kappa_reference(desc.pinocchio_arm(arm), q, mon.length_m[arm])
                assert mon.measure(arm, q) == pytest.approx(ref, rel=1e-6)

    @pytest.mark.parametrize("name", ["piper", "realman"])
    def test_home_and_the_demo_square_are_not_slowed(self, robots, name):
        robot = robots[name]
        mon = SingularityMonitor(robot.description)
        arm = robot.description.pinocchio_arm("left")
        assert mon.measure("left", _home(robot)) < mon.lower
        path = _square(arm, _home(robot))
        assert all(mon.speed_scale("left", a, b).scale == 1.0 for a, b in zip(path[:-1], path[1:]))
        assert max(mon.measure("left", q) for q in path) < 0.75 * mon.lower

    def test_the_aloha_demo_square_stays_clear_of_the_wrist_singularity(self, robots):
        """The ALOHA home bends the wrist to -0.6 rad (gym-aloha's -0.3 put the demo square
        through wrist_angle = 0, where this monitor halts): the square is never slowed."""
        robot = robots["aloha"]
        mon = SingularityMonitor(robot.description)
        path = _square(robot.description.pinocchio_arm("left"), _home(robot))
        assert min(abs(q[4]) for q in path) > 0.2
        assert all(mon.speed_scale("left", a, b).scale == 1.0 for a, b in zip(path[:-1], path[1:]))

    def test_wrist_singularity_slows_then_halts_and_leaving_is_free(self, robots):
        robot = robots["piper"]
        mon = SingularityMonitor(robot.description)
        home = _home(robot)
        j5 = np.arange(0.4, -0.001, -0.005)
        path = [np.r_[home[:4], v, home[5:]] for v in j5]
        kappa = [mon.measure("left", q) for q in path]
        assert np.all(np.diff(kappa) > 0) and kappa[0] < mon.lower and kappa[-1] > 1e6
        decisions = [mon.speed_scale("left", a, b) for a, b in zip(path[:-1], path[1:])]
        for dec, k in zip(decisions, kappa[1:]):
            if k <= mon.lower:
                assert dec.scale == 1.0 and dec.reason is ScaleReason.NONE
            elif k < mon.hard:
                assert 0.0 < dec.scale < 1.0 and dec.reason is ScaleReason.DECELERATE_FOR_SINGULARITY
                assert dec.scale == pytest.approx(1 - (k - mon.lower) / (mon.hard - mon.lower))
            else:
                assert dec.halt and dec.reason is ScaleReason.HALT_FOR_SINGULARITY and dec.detail
        first = next(i for i, d in enumerate(decisions) if d.halt)
        assert 0.05 < j5[first + 1] < 0.12  # halts about 5 degrees before the singularity
        leave = mon.speed_scale("left", path[-2], path[-10])
        assert leave.scale == 1.0 and not leave.halt

    def test_stretched_elbow_is_halted(self, robots):
        robot = robots["piper"]
        mon = SingularityMonitor(robot.description)
        home = _home(robot)
        j3 = np.linspace(-1.0, -2.75, 200)  # elbow straightens at J3 ~ -2.756
        path = [np.r_[home[:2], v, home[3:]] for v in j3]
        assert any(mon.speed_scale("left", a, b).halt for a, b in zip(path[:-1], path[1:]))

    def test_errors(self, robots):
        arms = {"left": robots["piper"].description.pinocchio_arm("left")}
        with pytest.raises(ValueError, match="pass lower and hard"):
            SingularityMonitor(arms)
        with pytest.raises(ValueError, match="lower < hard"):
            SingularityMonitor(arms, lower=30.0, hard=20.0)
        assert SingularityMonitor(arms, lower=10.0, hard=20.0, length_m=0.2).length_m == {"left": 0.2}
        model = pin.Model()
        j = model.addJoint(0, pin.JointModelRY(), pin.SE3.Identity(), "j")
        fid = model.addFrame(pin.Frame("tcp", j, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
        with pytest.raises(ModelError, match="z-revolute"):
            SingularityMonitor({"a": PinocchioArm(model, fid, ("j",), pin.SE3.Identity())}, 10.0, 20.0)


def _square(arm: PinocchioArm, home: np.ndarray, side_m: float = 0.1, steps: int = 20) -> list[np.ndarray]:
    """Joint path of the demo's square: from the home TCP, +x, +z, -x, -z in the world, fixed orientation."""
    data = arm.model.createData()
    pin.framesForwardKinematics(arm.model, data, home)
    start = pin.SE3(data.oMf[arm.tcp_frame_id])
    corners = side_m * np.array([[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1], [0, 0, 0]])
    path = [home.copy()]
    for c0, c1 in zip(corners[:-1], corners[1:]):
        for s in np.linspace(0.0, 1.0, steps + 1)[1:]:
            path.append(_ik(arm, path[-1], pin.SE3(start.rotation, start.translation + c0 + s * (c1 - c0))))
    return path


def _ik(arm: PinocchioArm, q: np.ndarray, target: pin.SE3) -> np.ndarray:
    data = arm.model.createData()
    q = q.copy()
    for _ in range(100):
        pin.framesForwardKinematics(arm.model, data, q)
        T = data.oMf[arm.tcp_frame_id]
        err = np.r_[target.translation - T.translation, pin.log3(target.rotation @ T.rotation.T)]
        if np.linalg.norm(err) < 1e-10:
            break
        J = pin.computeFrameJacobian(arm.model, data, q, arm.tcp_frame_id, LWA)
        q = q + J.T @ np.linalg.solve(J @ J.T + 1e-10 * np.eye(6), err)
    return q


# ---------------------------------------------------------------------------------------------
# Workspace
class TestWorkspaceBox:
    BOX = WorkspaceBox((0.0, -0.5, 0.0), (0.6, 0.5, 0.6))

    def test_contains(self):
        assert self.BOX.contains(np.array([0.3, 0.0, 0.3]))
        assert self.BOX.contains(np.array([0.6, 0.5, 0.0]))  # on the boundary
        assert not self.BOX.contains(np.array([0.7, 0.0, 0.3]))
        assert self.BOX.outside_m(np.array([0.9, 0.0, -0.4])) == pytest.approx(0.5)

    @pytest.mark.parametrize(
        ("now", "nxt", "halt"),
        [
            ((0.3, 0.0, 0.3), (0.35, 0.0, 0.3), False),  # inside
            ((0.59, 0.0, 0.3), (0.61, 0.0, 0.3), True),  # leaving
            ((0.65, 0.0, 0.3), (0.7, 0.0, 0.3), True),  # further out
            ((0.7, 0.0, 0.3), (0.65, 0.0, 0.3), False),  # coming back
            ((0.65, 0.0, 0.3), (0.65, 0.1, 0.3), False),  # outside, sliding along at the same distance
        ],
    )
    def test_decide(self, now, nxt, halt):
        decision = self.BOX.decide(np.array(now), np.array(nxt))
        assert decision.halt is halt and decision.scale == (0.0 if halt else 1.0)
        assert (decision.reason is ScaleReason.HALT_FOR_WORKSPACE) is halt

    @pytest.mark.parametrize(
        ("now", "step", "rest", "halt"),
        [
            # outside; braking would end closer in, but this tick's step goes further out
            ((0.65, 0.0, 0.3), (0.651, 0.0, 0.3), (0.64, 0.0, 0.3), True),
            ((0.59, 0.0, 0.3), (0.601, 0.0, 0.3), (0.595, 0.0, 0.3), True),  # the step leaves the box
            ((0.65, 0.0, 0.3), (0.649, 0.0, 0.3), (0.64, 0.0, 0.3), False),  # stepping back in
            ((0.65, 0.0, 0.3), (0.65, 0.01, 0.3), (0.65, 0.02, 0.3), False),  # sliding along, outside
            ((0.3, 0.0, 0.3), (0.31, 0.0, 0.3), (0.32, 0.0, 0.3), False),  # inside throughout
        ],
    )
    def test_a_step_that_goes_further_out_halts_whatever_the_rest_point(self, now, step, rest, halt):
        """Each joint brakes on its own, so the TCP's path to the rest point can rise before it
        falls: judging the rest point alone let the commanded TCP walk out of the box."""
        decision = self.BOX.decide(np.array(now), np.array(rest), np.array(step))
        assert decision.halt is halt and decision.scale == (0.0 if halt else 1.0)
        if halt:
            assert "out of the workspace" in decision.detail or "leave the workspace" in decision.detail

    def test_a_braking_path_that_bulges_out_halts_though_both_its_ends_are_inside(self):
        now, rest = np.array([0.59, 0.0, 0.3]), np.array([0.595, 0.0, 0.3])
        inside = np.array([[0.592, 0.0, 0.3], [0.598, 0.0, 0.3], rest])
        bulge = np.array([[0.592, 0.0, 0.3], [0.603, 0.0, 0.3], rest])
        assert not self.BOX.decide(now, rest, inside).halt
        decision = self.BOX.decide(now, rest, bulge)
        assert decision.halt and "brake out of the workspace by 3.00 mm" in decision.detail
        assert self.BOX.decide(now, rest, np.array([[0.592, np.nan, 0.3], rest])).halt  # non-finite

    def test_inside_margin(self):
        assert self.BOX.inside_margin_m(np.array([0.3, 0.0, 0.55])) == pytest.approx(0.05)
        assert self.BOX.inside_margin_m(np.array([0.7, 0.0, 0.3])) == 0.0

    @pytest.mark.parametrize(
        ("lo", "hi"), [((0, 0, 0), (1, 1, 0)), ((0, 0), (1, 1)), ((0, 0, np.nan), (1, 1, 1))]
    )
    def test_bad_corners_raise(self, lo, hi):
        with pytest.raises(ValueError):
            WorkspaceBox(lo, hi)
