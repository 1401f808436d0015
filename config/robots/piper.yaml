# AgileX PIPER, bimanual pair (two arms on one table, 0.6 m apart, both facing +x).
# Joint envelope: the vendor SDK's limits (piper_sdk 0.6.2 piper_param_manager), which are tighter
# than the URDF's for J4 and J6. Speed: 3 rad/s is the most the firmware accepts (0x474,
# 0..3000 x 0.001 rad/s); acceleration: 5 rad/s^2 is the most 0x475 accepts (0..500 x 0.01).
# The SDK publishes no jerk limit; 50 rad/s^3 reaches 5 rad/s^2 in 0.1 s.
robot: piper
description: piper
control_rate_hz: 200        # the SDK demos stream at 200 Hz; feedback arrives at 200 Hz
# Each arm on its own CAN bus (one USB-CAN adapter per arm). On the robot PC bring them up first:
#   sudo ip link set can0 up type can bitrate 1000000   (and can1)
# Any python-can interface works (`interface: slcan`, `pcan`, ...). With `devices: virtual` or
# `external` in service.yaml the interface and channel are replaced by the virtual device's.
arms:
  left:
    base_xyz_m: [0.0, 0.3, 0.0]
    base_rpy_rad: [0.0, 0.0, 0.0]
    driver: piper
    bus: {interface: socketcan, channel: can0}
  right:
    base_xyz_m: [0.0, -0.3, 0.0]
    base_rpy_rad: [0.0, 0.0, 0.0]
    driver: piper
    bus: {interface: socketcan, channel: can1}
joints:
  joint1: {position_rad: [-2.6179, 2.6179], velocity_rad_s: 3.0, acceleration_rad_s2: 5.0, jerk_rad_s3: 50.0}
  joint2: {position_rad: [0.0, 3.14], velocity_rad_s: 3.0, acceleration_rad_s2: 5.0, jerk_rad_s3: 50.0}
  joint3: {position_rad: [-2.967, 0.0], velocity_rad_s: 3.0, acceleration_rad_s2: 5.0, jerk_rad_s3: 50.0}
  joint4: {position_rad: [-1.745, 1.745], velocity_rad_s: 3.0, acceleration_rad_s2: 5.0, jerk_rad_s3: 50.0}
  joint5: {position_rad: [-1.22, 1.22], velocity_rad_s: 3.0, acceleration_rad_s2: 5.0, jerk_rad_s3: 50.0}
  joint6: {position_rad: [-2.09439, 2.09439], velocity_rad_s: 3.0, acceleration_rad_s2: 5.0, jerk_rad_s3: 50.0}
gripper:
  range_m: [0.0, 0.07]      # SDK gripper range 0..70 mm
  velocity_m_s: 0.1
# A ready pose: tool 0.41 m forward and 0.20 m up, wrist bent 0.4 rad (J5 = 0 aligns J4 and J6: singular);
# a 10 cm square up and to the side from here stays >= 0.3 rad inside every joint limit.
home_rad: [0.0, 1.4, -1.0, 0.0, 0.4, 0.0]
# Safety (safety/config.py; defaults for everything not set here). Each TCP stays in its box
# (world frame, m): the table in front of the pair, each arm up to its reach, above the table top.
safety:
  workspace:
    left:  {min_xyz_m: [-0.15, -0.25, 0.0], max_xyz_m: [0.70, 0.75, 0.70]}
    right: {min_xyz_m: [-0.15, -0.75, 0.0], max_xyz_m: [0.70, 0.25, 0.70]}
ik:
  max_iterations: 1
  position_margin_rad: 0.02
  # The elbow stretches straight at J3 = -2.756 rad (a singularity); past it the elbow bends the
  # other way. Reaching for a target out of range, the IK went through it to J3's limit and could
  # not come back: the arm stayed at its workspace wall while the hand returned. The IK keeps to
  # the home side (the arm's own limit stays the firmware's; the singularity band slows it there).
  position_min_rad: [null, null, -2.70, null, null, null]
