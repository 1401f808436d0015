# Realman RM75-B, bimanual pair (two 7-joint arms on one table, 0.6 m apart, facing +x).
# Joint envelope: the URDF's limits (rm_description rm_75.urdf), inside the datasheet's
# (+-178, +-130, +-178, +-135, +-178, +-128, +-360 deg). Speed: the movej_canfd pass-through
# ignores frames faster than 180 deg/s (3.14 rad/s), which is below J3-J7's 225 deg/s; 2.9 rad/s
# (166 deg/s) stays inside the driver's guard (95 % of 180 deg/s) so no frame is refused.
# Realman publishes no acceleration or jerk limits for pass-through; these are conservative.
robot: realman
description: rm75b
control_rate_hz: 200        # pass-through needs a period <= 10 ms; the wired port manages 2 ms
# Each arm has its own controller on the robot's Ethernet (factory address 192.168.1.18:8080; set the
# second one to .19). The controller pushes state over UDP to `push_ip`: this PC's address on that
# network. With `devices: virtual` or `external` the addresses are replaced by the virtual controllers'.
arms:
  left:
    base_xyz_m: [0.0, 0.3, 0.0]
    base_rpy_rad: [0.0, 0.0, 0.0]
    driver: realman
    bus: {host: 192.168.1.18, port: 8080, udp_bind_host: 0.0.0.0, push_ip: 192.168.1.100, udp_port: 8089}
  right:
    base_xyz_m: [0.0, -0.3, 0.0]
    base_rpy_rad: [0.0, 0.0, 0.0]
    driver: realman
    bus: {host: 192.168.1.19, port: 8080, udp_bind_host: 0.0.0.0, push_ip: 192.168.1.100, udp_port: 8090}
joints:
  joint1: {position_rad: [-3.1, 3.1], velocity_rad_s: 2.9, acceleration_rad_s2: 6.0, jerk_rad_s3: 60.0}
  joint2: {position_rad: [-2.268, 2.268], velocity_rad_s: 2.9, acceleration_rad_s2: 6.0, jerk_rad_s3: 60.0}
  joint3: {position_rad: [-3.1, 3.1], velocity_rad_s: 2.9, acceleration_rad_s2: 6.0, jerk_rad_s3: 60.0}
  joint4: {position_rad: [-2.355, 2.355], velocity_rad_s: 2.9, acceleration_rad_s2: 6.0, jerk_rad_s3: 60.0}
  joint5: {position_rad: [-3.1, 3.1], velocity_rad_s: 2.9, acceleration_rad_s2: 6.0, jerk_rad_s3: 60.0}
  joint6: {position_rad: [-2.233, 2.233], velocity_rad_s: 2.9, acceleration_rad_s2: 6.0, jerk_rad_s3: 60.0}
  joint7: {position_rad: [-6.28, 6.28], velocity_rad_s: 2.9, acceleration_rad_s2: 6.0, jerk_rad_s3: 60.0}
gripper:
  range_m: [0.0, 0.07]
  velocity_m_s: 0.1
home_rad: [0.0, 0.0, 0.0, 1.8, 0.0, 1.0, 0.0]   # tool 0.30 m forward, 0.20 m up, elbow and wrist bent
# Safety (safety/config.py; defaults for everything not set here). Each TCP stays in its box
# (world frame, m): the table in front of the pair, each arm up to its reach, above the table top.
safety:
  workspace:
    left:  {min_xyz_m: [-0.20, -0.30, 0.0], max_xyz_m: [0.85, 0.90, 0.90]}
    right: {min_xyz_m: [-0.20, -0.90, 0.0], max_xyz_m: [0.85, 0.30, 0.90]}
ik:
  max_iterations: 1
  position_margin_rad: 0.02
  posture_gain_per_s: 2.0
  posture_rad: [0.0, 0.0, 0.0, 1.8, 0.0, 1.0, 0.0]   # = home; the straight-up zero pose is singular
  # The elbow stretches straight at J4 = 0 (a singularity); reaching for a target out of range,
  # the IK went through it to the mirror elbow (J4 -1.8) and the arm, halted at the singularity
  # band, never followed the hand back. The IK keeps to the home side.
  position_min_rad: [null, null, null, 0.12, null, null, null]
