"""A simulated AgileX PIPER on a python-can bus, backed by a MuJoCo arm (the PIPER virtual device).

It answers the frames the real arm answers (facts: ``/work/shared/protocols/piper-can.md``), so
the vendor SDK and :class:`drivers.piper.PiperArm` both drive it unchanged; it reuses the
drivers' codecs from the device side.
"""

from __future__ import annotations

import logging
import math
import random
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import can
import numpy as np

from drivers import ArmLifecycle, JointCommand
from drivers.piper.commands import (
    GripperCommand,
    JointConfigCommand,
    JointTargetCommand,
    LimitQueryCommand,
    ModeCommand,
    MotionCtrl1Command,
    MotorEnableCommand,
    FirmwareQueryCommand,
    decode_command,
)
from drivers.piper.device import (
    corrupt_frame,
    encode_end_pose,
    encode_firmware,
    encode_gripper_feedback,
    encode_high_speed,
    encode_instruction_response,
    encode_joint_feedback,
    encode_low_speed,
    encode_motor_acc_limit,
    encode_motor_limit,
    encode_status,
)
from drivers.piper.enums import (
    COMMANDABLE_CTRL_MODES,
    ArmStatusCode,
    CtrlMode,
    DriverFlag,
    EmergencyStop,
    GripperFlag,
    LimitQuery,
    MoveMode,
)
from drivers.piper.feedback import TORQUE_CONSTANT_NM_PER_A
from drivers.piper.kinematics import flange_pose
from drivers.piper.device import CORRUPT_MODES, CorruptMode
from drivers.piper.protocol import Frame, Rejected, rad_to_mdeg

from .mujoco_arm import MujocoArm

__all__ = ["VirtualPiper", "VirtualPiperStats"]

_log = logging.getLogger(__name__)
GRIPPER_STROKE_MAX_M = 0.07
"""The firmware clamps gripper targets to 0..70 mm."""
REACHED_TOLERANCE_RAD = 0.002
"""0x2A1 B4 reports "reached" once every joint is this close to its target."""
MAX_CATCH_UP_S = 0.05
"""Most motion time one step of the motion thread makes up after it woke late [s]."""
SUPPLY_V = 24.0
"""Supply voltage reported in 0x261..0x266 [V]."""
TEMPERATURE_C = 30
"""Motor and driver temperature reported in 0x261..0x266 [°C]."""
INJECTED_OVER_TEMP_C = 85
"""Temperature reported with an injected over-temperature bit when none is given [°C] (the
firmware's threshold is not published; this is an assumed value)."""
INJECTED_LOW_VOLTAGE_V = 18.0
"""Supply reported with an injected voltage-low bit when none is given [V] (assumed value)."""
HOLDING_ARM_STATUS = frozenset({ArmStatusCode.EMERGENCY_STOP, ArmStatusCode.COLLISION})
"""Forced 0x2A1 arm_status codes under which the virtual arm holds where it is and ignores
targets, as it does after a 0x150 quick stop."""
_DRIVER_OWNED = int(DriverFlag.ENABLED)
_GRIPPER_OWNED = int(GripperFlag.ENABLED | GripperFlag.HOMED)


@dataclass(frozen=True)
class VirtualPiperStats:
    """Counts since :meth:`VirtualPiper.start`; ``feedback_frames_per_s`` is the achieved rate."""

    elapsed_s: float
    frames_sent: int
    feedback_frames_sent: int
    feedback_frames_per_s: float
    frames_received: int
    commands_applied: int
    commands_ignored: int
    frames_rejected: int
    send_errors: int
    max_lateness_s: float
    frames_dropped: int = 0
    """Frames not sent because of :meth:`VirtualPiper.inject` ``drop_fraction``."""
    frames_corrupted: int = 0
    """Frames sent corrupted (:meth:`VirtualPiper.inject` ``corrupt_fraction``)."""
    frames_silenced: int = 0
    """Frames not sent while :meth:`VirtualPiper.silence` was on."""


class VirtualPiper:
    """PIPER firmware stand-in: CAN in, MuJoCo arm out.

    What it does: streams 0x2A1..0x2A8 and 0x251..0x256 every ``period_s`` (200 Hz) and
    0x261..0x266 every ``low_speed_every`` periods (40 Hz), about 3 040 frames/s, in one burst per
    period; enables/disables motors per 0x471 (1..6, 7 and 0xFF = all; B5 bit 6 of 0x261..0x266),
    executing motion only while all six are enabled; takes ctrl_mode/move_mode/speed from 0x151
    and reports them in 0x2A1; executes each 0x155..0x157 frame on its own, only in CAN control +
    MOVE J, enabled and not stopped, moving each joint towards its target at most
    ``max_joint_speed_rad_s`` x speed % (per joint, no synchronisation); refuses a frame with a
    target outside the joint limits (the backend spec's limits, quantised as the SDK does),
    setting arm_status 0x04 and the angle-limit bits, which clear when that joint gets a valid
    target or on 0x475 clear-error; gripper 0x159 (enable codes, stroke clamped to 0..70 mm and the
    spec range); quick stop 0x150 [01] (arm_status 0x01, holds where it is, targets ignored) and
    0x150 [02] (clears errors and the stop, drops motor power, ctrl_mode back to standby, as the
    SDK's ``ResetPiper`` describes); 0x475 clear-error / max-acceleration; 0x472 -> 0x473/0x47C
    from the spec's limits; 0x4AF -> two frames ``xx`` + ``firmware`` after
    ``firmware_reply_delay_s``; 0x476 acknowledgements of 0x471 and 0x475.

    What it does not model: MOVE P/L/C/M/CPV, end-pose and MIT commands, the firmware's MOVE J
    trajectory profile (a per-joint speed clamp instead), teach/trajectory functions (0x150 B1/B2),
    joint zeroing (acknowledged, success flag 0), 0x474 limit changes, 0x470 id offsets, 0x477
    parameter enquiries, faults of its own (temperatures and voltage are constant; the only
    faults are the injected ones, below), gripper effort, bus arbitration and timing, CAN errors
    other than the injected ones, and a disabled joint going limp (any disabled motor brakes the
    whole simulated arm; the gripper moves only while the arm is enabled). 0x251..0x256 B4-7 carries the joint angle in 0.001 deg
    (the real unit is undocumented). All replies leave in the next feedback burst (<= ``period_s``).
    The simulated servo gets the setpoint and, as velocity feed-forward, the setpoint's speed over
    the last period. Two threads serve the bus (:meth:`start`); :meth:`receive` and :meth:`tick`
    are what they do per frame and per period, for a test that plays the schedule itself.

    Fault injection (for tests; thread-safe, changes what goes out on the bus, never the driver):

    * :meth:`inject`: drop or corrupt a random fraction of every frame the device sends
      (feedback and replies alike);
    * :meth:`silence`: send nothing at all (a node whose transmitter died); commands are still
      received and executed, so the arm keeps moving to its last target;
    * :meth:`set_arm_status`, :meth:`set_error_bits`: force 0x2A1 B1 / OR bits into B6-B7;
      forcing EMERGENCY_STOP or COLLISION holds the arm as the 0x150 quick stop does (the facts
      say nothing of the collision stop; holding is inferred);
    * :meth:`set_driver_status`: OR fault bits into a motor's 0x261..0x266 B5, with matching
      temperatures or voltage; :meth:`set_gripper_status`: OR bits into 0x2A8 B6. These are
      reported only: the simulated motors keep working;
    * :meth:`set_joint_reading`: report a fixed angle for one joint (a faulty encoder);
    * :meth:`clear_injections`: back to a healthy device.

    Args:
        backend: the simulated arm (six joints); connected by :meth:`start` if it is not yet.
        bus: the bus to serve (a python-can ``virtual`` channel or a vcan); not shut down by
            :meth:`stop` unless ``owns_bus``.
        firmware: the firmware string reported on 0x4AF.
        period_s: feedback period [s].
        low_speed_every: 0x261..0x266 go out every this many periods.
        firmware_reply_delay_s: delay of the 0x4AF reply [s] (the SDK clears its buffer right
            after sending the query and loses a faster reply).
        max_joint_speed_rad_s: joint speed at 100 % [rad/s] (the 0x474 maximum, 3 rad/s).
    """

    def __init__(
        self,
        backend: MujocoArm,
        bus: can.BusABC,
        firmware: str = "S-V1.6-3",
        *,
        period_s: float = 0.005,
        low_speed_every: int = 5,
        firmware_reply_delay_s: float = 0.01,
        max_joint_speed_rad_s: float = 3.0,
        owns_bus: bool = False,
    ) -> None:
        if backend.spec.n_joints != 6:
            raise ValueError(f"a PIPER has 6 joints; backend {backend.spec.name!r} has {backend.spec.n_joints}")
        self.backend = backend
        self.bus = bus
        self.firmware = firmware
        self.period_s = period_s
        self.low_speed_every = low_speed_every
        self.firmware_reply_delay_s = firmware_reply_delay_s
        self.max_joint_speed_rad_s = max_joint_speed_rad_s
        self._owns_bus = owns_bus
        lim = backend.spec.limits
        self._lo_mdeg = [rad_to_mdeg(v) for v in lim.position_min_rad.tolist()]
        self._hi_mdeg = [rad_to_mdeg(v) for v in lim.position_max_rad.tolist()]
        self._acc_rad_s2 = np.minimum(lim.acceleration_max_rad_s2, 5.0).tolist()
        grip = backend.spec.gripper
        self._grip_lo = max(grip.min_m, 0.0) if grip else 0.0
        self._grip_hi = min(grip.max_m, GRIPPER_STROKE_MAX_M) if grip else GRIPPER_STROKE_MAX_M
        self._lock = threading.Lock()
        self._stop_event = threading.Event()
        self._threads: list[threading.Thread] = []
        # device state (guarded by _lock)
        self._enabled = [False] * 6
        self._gripper_enabled = False
        self._ctrl_mode = CtrlMode.STANDBY
        self._move_mode = MoveMode.MOVE_P
        self._speed_percent = 100
        self._estop = False
        self._limit_bits = 0  # bit j: joint j's last target was beyond its limit
        self._target: list[float] | None = None
        self._gripper_target: float | None = None
        self._pending: list[tuple[float, Frame]] = []
        # motion state (the motion thread's, or tick()'s caller's)
        self._setpoint: list[float] | None = None
        self._estop_applied = False
        self._ticks = 0
        self._last_tick_s: float | None = None
        self._trail: deque[tuple[float, list[float]]] = deque()  # (time, setpoint) of recent ticks
        # counters
        self._n_sent = self._n_feedback = self._n_rx = self._n_applied = self._n_ignored = 0
        self._n_rejected = self._n_send_errors = 0
        self._n_dropped = self._n_corrupted = self._n_silenced = 0
        self._t0 = 0.0
        self._max_late = 0.0
        # fault injection (guarded by _lock)
        self._rng = random.Random()
        self._drop_fraction = 0.0
        self._corrupt_fraction = 0.0
        self._corrupt_mode: str = "payload"
        self._silenced = False
        self._forced_arm_status: int | None = None
        self._forced_err_code = 0
        self._forced_driver: dict[int, tuple[int, float | None, float | None, float | None, float | None]] = {}
        self._forced_gripper = 0
        self._forced_reading: dict[int, float] = {}  # joint index -> reported angle [rad]

    # -- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        """Start serving: a receiver thread and a 200 Hz feedback/motion thread (idempotent)."""
        if self._threads:
            return
        if self.backend.lifecycle is ArmLifecycle.UNCONFIGURED:
            self.backend.connect()
        self._stop_event.clear()
        self._t0 = time.perf_counter()
        for target, name in ((self._rx_loop, "rx"), (self._tx_loop, "tx")):
            t = threading.Thread(target=target, name=f"virtual-piper-{name}", daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        """Stop both threads (idempotent); shut the bus down if this device owns it."""
        self._stop_event.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        if self._owns_bus:
            self._owns_bus = False
            self.bus.shutdown()

    def __enter__(self) -> VirtualPiper:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def stats(self) -> VirtualPiperStats:
        elapsed = time.perf_counter() - self._t0 if self._t0 else 0.0
        with self._lock:
            return VirtualPiperStats(
                elapsed, self._n_sent, self._n_feedback, self._n_feedback / elapsed if elapsed > 0 else 0.0,
                self._n_rx, self._n_applied, self._n_ignored, self._n_rejected, self._n_send_errors, self._max_late,
                self._n_dropped, self._n_corrupted, self._n_silenced,
            )  # fmt: skip

    @property
    def motors_enabled(self) -> tuple[bool, ...]:
        with self._lock:
            return tuple(self._enabled)

    # -- fault injection -----------------------------------------------------------------------
    def inject(
        self,
        *,
        drop_fraction: float = 0.0,
        corrupt_fraction: float = 0.0,
        corrupt_mode: CorruptMode = "payload",
        seed: int | None = None,
    ) -> None:
        """Drop or corrupt a random fraction of the frames the device sends from now on.

        Each frame is dropped with probability ``drop_fraction``, else corrupted with
        probability ``corrupt_fraction`` (so they must not add up to more than 1). Replaces the
        previous fractions. A real CAN controller drops most corrupted frames on their CRC;
        these model what gets past it, a faulty node sending bad frames:

        * ``"payload"``: id and length kept, 1 or 2 random bytes XOR-ed with a random non-zero
          value (the decoder rejects implausible values, mis-decodes plausible ones);
        * ``"dlc"``: the data cut to a random shorter length (0..DLC-1);
        * ``"id"`` (also spelt ``"random_id"``): the payload under a random other 11-bit id
          (unknown ids are rejected, a known one decodes the payload as that frame).

        Args:
            drop_fraction: in [0, 1].
            corrupt_fraction: in [0, 1].
            corrupt_mode: one of :data:`CORRUPT_MODES`.
            seed: seed of the random choices; ``None`` keeps the current generator.

        Raises:
            ValueError: a fraction outside [0, 1], their sum above 1, or an unknown mode.
        """
        for name, value in (("drop_fraction", drop_fraction), ("corrupt_fraction", corrupt_fraction)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
        if drop_fraction + corrupt_fraction > 1.0:
            total = drop_fraction + corrupt_fraction
            raise ValueError(f"drop_fraction + corrupt_fraction must not exceed 1, got {total:g}")
        if corrupt_mode not in CORRUPT_MODES:
            raise ValueError(f"corrupt_mode {corrupt_mode!r} is not one of {', '.join(CORRUPT_MODES)}")
        with self._lock:
            self._drop_fraction, self._corrupt_fraction = float(drop_fraction), float(corrupt_fraction)
            self._corrupt_mode = corrupt_mode
            if seed is not None:
                self._rng = random.Random(seed)

    def silence(self, on: bool = True) -> None:
        """Stop (``True``) or restart (``False``) sending every frame. Commands are still
        received and executed: the arm keeps moving to its last target. Replies due while
        silent are lost."""
        with self._lock:
            self._silenced = bool(on)

    def set_arm_status(self, code: int | ArmStatusCode | None) -> None:
        """Report ``code`` (0x00..0xFF) in 0x2A1 B1 instead of the device's own status, or
        ``None`` to stop forcing it. While EMERGENCY_STOP or COLLISION is forced the arm holds
        where it is and ignores targets, as after a 0x150 quick stop; it follows targets again
        once the code is no longer forced (the real firmware latches its quick stop until
        0x150 [02]; send that through the driver to model the latch).

        Raises:
            ValueError: ``code`` is not a byte.
        """
        if code is not None:
            code = _byte("arm_status", code)
        with self._lock:
            self._forced_arm_status = code

    def set_error_bits(self, *, angle_limit: Iterable[int] = (), comm_error: Iterable[int] = ()) -> None:
        """OR error bits into 0x2A1 B6-B7 from now on (replacing earlier forced bits; both empty
        stops forcing): ``angle_limit`` joints (1..6) get their bit 8+k-1, ``comm_error`` joints
        their bit k-1. Reported only; the arm keeps following targets.

        Raises:
            ValueError: a joint number outside 1..6.
        """
        bits = 0
        for name, joints, shift in (("angle_limit", angle_limit, 8), ("comm_error", comm_error, 0)):
            for k in joints:
                bits |= 1 << (shift + _motor(f"{name} joint", k) - 1)
        with self._lock:
            self._forced_err_code = bits

    def set_driver_status(
        self,
        motor: int,
        flags: int | DriverFlag,
        *,
        motor_temp_c: float | None = None,
        driver_temp_c: float | None = None,
        voltage_v: float | None = None,
        bus_current_a: float | None = None,
    ) -> None:
        """OR ``flags`` into motor ``motor``'s (1..6) 0x261..0x266 B5 and report the given values.

        The ENABLED bit (bit 6) stays the device's own. With MOTOR_OVER_TEMP / DRIVER_OVER_TEMP
        and no temperature given the motor / driver reports :data:`INJECTED_OVER_TEMP_C`; with
        VOLTAGE_LOW and no voltage, :data:`INJECTED_LOW_VOLTAGE_V`. ``flags`` 0 with no values
        stops forcing that motor. Reported only: the simulated motor keeps working.

        Raises:
            ValueError: ``motor`` outside 1..6 or ``flags`` not a byte.
        """
        k = _motor("motor", motor)
        bits = _byte("flags", flags) & ~_DRIVER_OWNED
        if motor_temp_c is None and bits & DriverFlag.MOTOR_OVER_TEMP:
            motor_temp_c = INJECTED_OVER_TEMP_C
        if driver_temp_c is None and bits & DriverFlag.DRIVER_OVER_TEMP:
            driver_temp_c = INJECTED_OVER_TEMP_C
        if voltage_v is None and bits & DriverFlag.VOLTAGE_LOW:
            voltage_v = INJECTED_LOW_VOLTAGE_V
        override = (bits, motor_temp_c, driver_temp_c, voltage_v, bus_current_a)
        with self._lock:
            if override == (0, None, None, None, None):
                self._forced_driver.pop(k, None)
            else:
                self._forced_driver[k] = override

    def set_gripper_status(self, flags: int | GripperFlag) -> None:
        """OR ``flags`` into 0x2A8 B6 from now on (0 stops forcing). ENABLED and HOMED stay the
        device's own. Reported only: the simulated gripper keeps working.

        Raises:
            ValueError: ``flags`` is not a byte.
        """
        bits = _byte("flags", flags) & ~_GRIPPER_OWNED
        with self._lock:
            self._forced_gripper = bits

    def set_joint_reading(self, motor: int, position_rad: float | None) -> None:
        """Report ``position_rad`` as motor ``motor``'s (1..6) angle in 0x2A5..0x2A7 and
        0x251..0x256 instead of the simulated one (a faulty encoder), or ``None`` to stop.
        Reported only: the simulated joint keeps following its targets.

        Raises:
            ValueError: ``motor`` outside 1..6.
        """
        k = _motor("motor", motor) - 1
        with self._lock:
            if position_rad is None:
                self._forced_reading.pop(k, None)
            else:
                self._forced_reading[k] = float(position_rad)

    def clear_injections(self) -> None:
        """Undo every injection: no drops, no corruption, not silent, nothing forced. (A quick
        stop or limit bits the device set itself stay until cleared the usual way.)"""
        with self._lock:
            self._drop_fraction = self._corrupt_fraction = 0.0
            self._silenced = False
            self._forced_arm_status = None
            self._forced_err_code = 0
            self._forced_driver.clear()
            self._forced_gripper = 0
            self._forced_reading.clear()

    def _holding(self) -> bool:
        """The arm holds and ignores targets (lock held)."""
        return self._estop or self._forced_arm_status in HOLDING_ARM_STATUS

    # -- receiving ------------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        while not self._stop_event.is_set():
            try:
                msg = self.bus.recv(0.05)
            except (can.CanError, OSError, ValueError):
                self._stop_event.wait(0.05)
                continue
            if msg is not None:
                self.receive(msg, time.perf_counter())

    def receive(self, msg: can.Message, now_s: float) -> None:
        """Take one frame off the bus at ``now_s`` [perf_counter s]: what the receiver thread
        does with each frame, callable on its own to play a bus in lock-step (a test)."""
        with self._lock:
            self._n_rx += 1
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
                self._n_rejected += 1
                return
            cmd = decode_command(msg.arbitration_id, msg.data)
            if isinstance(cmd, Rejected):
                self._n_rejected += 1
            elif self._apply(cmd, now_s):
                self._n_applied += 1
            else:
                self._n_ignored += 1

    def _apply(self, cmd: object, now: float) -> bool:  # noqa: C901, PLR0911, PLR0912 - one branch per command
        """Change the device state for one command (lock held). Returns False if ignored."""
        if isinstance(cmd, JointTargetCommand):
            return self._apply_targets(cmd)
        if isinstance(cmd, ModeCommand):
            if cmd.ctrl_mode not in COMMANDABLE_CTRL_MODES or cmd.move_mode is MoveMode.UNKNOWN or cmd.speed_percent > 100:
                return False
            self._ctrl_mode, self._move_mode, self._speed_percent = cmd.ctrl_mode, cmd.move_mode, cmd.speed_percent
            return True
        if isinstance(cmd, GripperCommand):
            if cmd.code.value < 0:
                return False
            self._gripper_enabled = cmd.code.enables
            if self._gripper_enabled:
                self._gripper_target = min(max(cmd.stroke_m, self._grip_lo), self._grip_hi)
            return True
        if isinstance(cmd, MotorEnableCommand):
            motors = range(6) if cmd.motor in (7, 0xFF) else [cmd.motor - 1] if 1 <= cmd.motor <= 6 else []
            for k in motors:
                self._enabled[k] = cmd.enable
            if cmd.motor == 0xFF:
                self._gripper_enabled = cmd.enable
            self._reply(now, encode_instruction_response(0x71))
            return bool(motors)
        if isinstance(cmd, MotionCtrl1Command):
            if cmd.emergency_stop is EmergencyStop.QUICK_STOP:
                self._estop = True
            elif cmd.emergency_stop is EmergencyStop.RESUME:
                self._estop = False
                self._limit_bits = 0
                self._enabled = [False] * 6
                self._gripper_enabled = False
                self._ctrl_mode = CtrlMode.STANDBY
            else:
                return False
            return True
        if isinstance(cmd, JointConfigCommand):
            joints = range(6) if cmd.joint == 7 else [cmd.joint - 1] if 1 <= cmd.joint <= 6 else []
            for k in joints:
                if cmd.clear_error:
                    self._limit_bits &= ~(1 << k)
                if cmd.acc_valid and cmd.max_acc_rad_s2 is not None:
                    self._acc_rad_s2[k] = cmd.max_acc_rad_s2
            self._reply(now, encode_instruction_response(0x75, False))
            return bool(joints)
        if isinstance(cmd, LimitQueryCommand):
            k = cmd.motor - 1
            if not 0 <= k < 6 or cmd.content is LimitQuery.UNKNOWN:
                return False
            if cmd.content is LimitQuery.ANGLE_AND_SPEED:
                lim = self.backend.spec.limits
                frame = encode_motor_limit(
                    cmd.motor, float(lim.position_max_rad[k]), float(lim.position_min_rad[k]),
                    min(float(lim.velocity_max_rad_s[k]), self.max_joint_speed_rad_s),
                )  # fmt: skip
            else:
                frame = encode_motor_acc_limit(cmd.motor, self._acc_rad_s2[k])
            self._reply(now, frame)
            return True
        if isinstance(cmd, FirmwareQueryCommand):
            for frame in encode_firmware(self.firmware):
                self._reply(now + self.firmware_reply_delay_s, frame)
            return True
        return False

    def _apply_targets(self, cmd: JointTargetCommand) -> bool:
        executable = (
            self._ctrl_mode is CtrlMode.CAN_CTRL
            and self._move_mode is MoveMode.MOVE_J
            and all(self._enabled)
            and not self._holding()
            and self._target is not None
        )
        if not executable:
            return False
        j = cmd.first_joint
        beyond = [k for k, v in zip((j, j + 1), cmd.position_mdeg) if not self._lo_mdeg[k] <= v <= self._hi_mdeg[k]]
        for k in (j, j + 1):
            if k in beyond:
                self._limit_bits |= 1 << k
            else:
                self._limit_bits &= ~(1 << k)
        if beyond:
            return False
        self._target[j], self._target[j + 1] = cmd.position_rad
        return True

    def _reply(self, due_s: float, frame: Frame) -> None:
        self._pending.append((due_s, frame))

    # -- the 200 Hz feedback and motion thread ----------------------------------------------------
    def _tx_loop(self) -> None:
        deadline = time.perf_counter()
        self._last_tick_s = deadline
        while not self._stop_event.is_set():
            now = time.perf_counter()
            self._max_late = max(self._max_late, now - deadline)
            self.tick(now)
            deadline += self.period_s
            if now - deadline > 0.1:  # fell far behind (a stalled host): skip, do not burst
                deadline = now
            self._stop_event.wait(max(0.0, deadline - time.perf_counter()))

    def tick(self, now_s: float) -> None:
        """One period of the firmware at ``now_s`` [perf_counter s]: move the setpoint, command
        the servo, send the feedback burst and the replies due. The motion thread calls it every
        ``period_s``; a test calls it on its own schedule to play a late or bursty thread."""
        # The time the firmware's motion would have had since the last tick: a thread woken
        # late moves the setpoint as far as the joint speed allows in that time (the physics
        # kept running meanwhile), capped so a long host stall is no leap.
        last = self._last_tick_s if self._last_tick_s is not None else now_s
        dt = min(max(now_s - last, 0.0), MAX_CATCH_UP_S)
        self._last_tick_s = now_s
        low_speed = self._ticks % self.low_speed_every == 0
        self._step(now_s, dt, low_speed)
        self._ticks += 1

    def _step(self, now: float, dt: float, low_speed: bool) -> None:
        backend = self.backend
        setpoint, estop_applied = self._setpoint, self._estop_applied
        state = backend.read(now)
        q = state.position_rad.tolist()
        with self._lock:
            all_enabled, estop = all(self._enabled), self._holding()
            if estop and not estop_applied or not all_enabled or self._target is None:
                self._target = q[:]  # a stop, a disable or a fresh enable holds where the arm is
            target, speed, grip = self._target[:], self._speed_percent, self._gripper_target
            due = [f for t, f in self._pending if t <= now]
            self._pending = [(t, f) for t, f in self._pending if t > now]
            enabled, grip_on = self._enabled[:], self._gripper_enabled
            ctrl, move, bits = self._ctrl_mode, self._move_mode, self._limit_bits
            own_estop, forced_status, forced_err = self._estop, self._forced_arm_status, self._forced_err_code
            forced_driver, forced_gripper = dict(self._forced_driver), self._forced_gripper
            reported = [self._forced_reading.get(j, v) for j, v in enumerate(q)]
        if all_enabled and backend.lifecycle is ArmLifecycle.INACTIVE:
            backend.enable()
            setpoint = q[:]
            self._trail.clear()
        elif not all_enabled and backend.lifecycle is ArmLifecycle.ACTIVE:
            backend.disable()
        if estop and not estop_applied:
            backend.stop()
            setpoint = q[:]
            self._trail.clear()
        estop_applied = estop
        if backend.lifecycle is ArmLifecycle.ACTIVE and not estop:
            setpoint = setpoint if setpoint is not None else q[:]
            max_step = self.max_joint_speed_rad_s * speed / 100.0 * dt
            for j in range(6):
                setpoint[j] += min(max(target[j] - setpoint[j], -max_step), max_step)
            vel = self._trail_velocity(now, setpoint)
            backend.write(JointCommand(now, np.array(setpoint), np.array(vel), grip if grip_on else None), now)
        moving = any(abs(t - v) > REACHED_TOLERANCE_RAD for t, v in zip(target, q))
        if forced_status is not None:
            arm_status = forced_status
        elif own_estop:
            arm_status = ArmStatusCode.EMERGENCY_STOP
        elif bits:
            arm_status = ArmStatusCode.TARGET_EXCEEDS_LIMIT
        else:
            arm_status = ArmStatusCode.NORMAL
        frames = [encode_status(ctrl, arm_status, move, 0, 1 if moving else 0, 0, bits << 8 | forced_err)]
        xyz, rpy = flange_pose(q)
        frames += encode_end_pose(xyz.tolist(), rpy.tolist())
        frames += encode_joint_feedback(reported)
        flags = GripperFlag.HOMED | (GripperFlag.ENABLED if grip_on else 0) | forced_gripper
        frames.append(encode_gripper_feedback(state.gripper_position_m, 0.0, flags))
        qd, tau = state.velocity_rad_s.tolist(), state.effort_nm.tolist()
        for j in range(6):
            frames.append(encode_high_speed(j + 1, qd[j], tau[j] / TORQUE_CONSTANT_NM_PER_A[j], rad_to_mdeg(reported[j])))
        if low_speed:
            for j in range(6):
                own = DriverFlag.ENABLED if enabled[j] else 0
                forced = forced_driver.get(j + 1)
                if forced is None:
                    frames.append(encode_low_speed(j + 1, SUPPLY_V, TEMPERATURE_C, TEMPERATURE_C, own))
                    continue
                fbits, t_mot, t_drv, volt, bus_a = forced
                frames.append(encode_low_speed(
                    j + 1, SUPPLY_V if volt is None else volt, TEMPERATURE_C if t_drv is None else t_drv,
                    TEMPERATURE_C if t_mot is None else t_mot, own | fbits, 0.0 if bus_a is None else bus_a,
                ))  # fmt: skip
        n_feedback = len(frames)
        self._send(frames + due, n_feedback)
        self._setpoint, self._estop_applied = setpoint, estop_applied

    def _trail_velocity(self, now: float, setpoint: list[float]) -> list[float]:
        """The setpoint's velocity over the last period or more [rad/s], the servo's feed-forward.

        Not this step's own step / dt: a tx thread woken late runs several steps within a
        millisecond, and a target frame landing in one of them made that a spurious full-speed
        velocity (and one a step too short to cover a frame, much too low). The servo point
        leads the setpoint by kv/kp x velocity (0.1 s on the PIPER's shoulder) and is held
        until the next step, 10-30 ms later on a loaded host, so a spurious 3 rad/s ran the arm
        up to 0.03 rad past the targets it was sent: past its joint limit at a full-speed
        approach (tests/test_virtual_piper.py plays such a schedule). Over a period or more the
        average is the stream's own speed, and at most the joint speed, as the setpoint moves no
        faster.
        """
        trail = self._trail
        trail.append((now, setpoint[:]))
        while len(trail) > 1 and trail[1][0] <= now - self.period_s:  # trail[0]: the newest a period old
            trail.popleft()
        t_old, old = trail[0]
        span_s = now - t_old
        if span_s <= 0.0:
            return [0.0] * 6
        return [(s - o) / span_s for s, o in zip(setpoint, old)]

    def _send(self, frames: list[Frame], n_feedback: int) -> None:
        with self._lock:
            silenced, drop, corrupt = self._silenced, self._drop_fraction, self._corrupt_fraction
            mode, rng = self._corrupt_mode, self._rng
        if silenced:
            with self._lock:
                self._n_silenced += len(frames)
            return
        sent = sent_feedback = errors = dropped = corrupted = 0
        send_many = getattr(self.bus, "send_many", None)  # a canlink hub: the burst in one write
        burst: list[can.Message] = []
        for k, frame in enumerate(frames):
            arbitration_id, data = frame.arbitration_id, frame.data
            if drop or corrupt:
                r = rng.random()
                if r < drop:
                    dropped += 1
                    continue
                if r < drop + corrupt:
                    arbitration_id, data = corrupt_frame(rng, mode, arbitration_id, data)
                    corrupted += 1
            msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
            if send_many is not None:
                burst.append(msg)
                sent += 1
                sent_feedback += k < n_feedback
                continue
            try:
                self.bus.send(msg)
                sent += 1
                sent_feedback += k < n_feedback
            except (can.CanError, OSError, ValueError) as err:
                errors += 1
                if self._n_send_errors == 0:
                    _log.warning("virtual PIPER: send failed: %s", err)
        if burst:
            send_many(burst)  # never raises: a client that cannot take it is dropped off the hub
        with self._lock:
            self._n_sent += sent
            self._n_feedback += sent_feedback
            self._n_send_errors += errors
            self._n_dropped += dropped
            self._n_corrupted += corrupted


def _byte(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= int(value) <= 0xFF:
        raise ValueError(f"{name} must be a byte 0x00..0xFF, got {value!r}")
    return int(value)


def _motor(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= int(value) <= 6:
        raise ValueError(f"{name} must be 1..6 (PIPER numbers its joints and motors from 1), got {value!r}")
    return int(value)
