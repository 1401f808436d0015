# Trossen ViperX 300 s bimanual (ALOHA), from the gym-aloha 0.1.5 assets. The mounts are the
# asset's (the right arm is yawed by 3.1416 rad) and cannot be changed here.
# Joint envelope: the asset's ranges; speeds from the servos' no-load speeds
# (XM540-W270 ~3.2 rad/s on shoulder/elbow, XM430-W350 ~4.8 rad/s on the wrist).
# Acceleration and jerk: ALOHA runs its puppet arms with the servos' profile off (profile
# velocity and acceleration 0 in its puppet mode configs), so they follow as fast as their torque
# allows. The limits here are the monitor's envelope around that. gym-aloha's scripted Transfer
# Cube commands (the shipped policy's training data) reach 47 rad/s^2 and 3,500 rad/s^3 at p99 of
# their ticks (111 and 5,900 at most) at the waypoint corners. At 30 rad/s^2 and 600 rad/s^3 the
# filter changed 66 % of the policy's commands, even with its chunks ensembled; at these values it
# clamps 1-5 %. Through the service the policy then finishes 20 of 20 hand-overs, against 3 of 10
# at 30 / 600 without ensembling (README, "Assisted Transfer Cube through the service").
robot: aloha
description: vx300s
control_rate_hz: 50         # ALOHA/ACT record and replay at DT = 0.02 s
# Each arm on its own U2D2 (USB serial, 1 Mbit/s); ALOHA's udev rules name them as below. Servo ids,
# mounting (Drive_Mode) and the gripper map default to the vx300s layout (drivers/viperx/config.py).
# With `devices: virtual` or `external` the port is replaced by the virtual arm's pseudo-terminal.
arms:
  left:
    base_xyz_m: [-0.469, 0.5, 0.0]
    base_rpy_rad: [0.0, 0.0, 0.0]
    driver: viperx
    bus: {port: /dev/ttyDXL_puppet_left}
  right:
    base_xyz_m: [0.469, 0.5, 0.0]
    base_rpy_rad: [0.0, 0.0, 3.1416]
    driver: viperx
    bus: {port: /dev/ttyDXL_puppet_right}
joints:
  waist:        {position_rad: [-3.14158, 3.14158], velocity_rad_s: 3.0, acceleration_rad_s2: 60.0, jerk_rad_s3: 3000.0}
  shoulder:     {position_rad: [-1.85005, 1.25664], velocity_rad_s: 3.0, acceleration_rad_s2: 60.0, jerk_rad_s3: 3000.0}
  elbow:        {position_rad: [-1.76278, 1.6057], velocity_rad_s: 3.0, acceleration_rad_s2: 60.0, jerk_rad_s3: 3000.0}
  forearm_roll: {position_rad: [-3.14158, 3.14158], velocity_rad_s: 4.5, acceleration_rad_s2: 60.0, jerk_rad_s3: 3000.0}
  wrist_angle:  {position_rad: [-1.8675, 2.23402], velocity_rad_s: 4.5, acceleration_rad_s2: 60.0, jerk_rad_s3: 3000.0}
  wrist_rotate: {position_rad: [-3.14158, 3.14158], velocity_rad_s: 4.5, acceleration_rad_s2: 60.0, jerk_rad_s3: 3000.0}
gripper:
  range_m: [0.042, 0.114]   # finger slides 0.021..0.057 m each
  # A normalised gripper (recordings, the policy's state and actions) in ALOHA's convention, which
  # the shipped policy was trained on: gym-aloha's PUPPET_GRIPPER_POSITION_CLOSE/OPEN (finger
  # 0.01844 / 0.05800 m), i.e. 0 and 1 lie a little beyond the fingers' travel.
  normalised_m: [0.03688, 0.116]
  velocity_m_s: 0.1
# gym-aloha's START_ARM_POSE with the wrist bent 0.3 rad further (-0.6 instead of -0.3): the wrist
# singularity (wrist_angle = 0, forearm roll and wrist rotate aligned) stays out of a 10 cm teleop square.
home_rad: [0.0, -0.96, 1.16, 0.0, -0.6, 0.0]
# Safety (safety/config.py; defaults for everything not set here). Each TCP stays in its box
# (world frame, m): over the shared table between the arms, above its top.
safety:
  # gym-aloha's tasks cross the wrist singularity in joint space (Transfer Cube at ~1 s): the
  # singularity band keeps guarding teleop's IK, not the policy's joint targets.
  singularity_joint_space: false
  # Contact that is the task, not a collision (MoveIt's allowed collision matrix): the hand-over
  # brings the two grippers within a cube's width of each other (their 4 cm capsules overlap by
  # ~2 cm), and a grasp brings a gripper down to the table top. Every other pair stays checked:
  # the wrists, forearms and upper arms against each other and against the table.
  allowed_contacts:
    - [vx300s_left/gripper_link, vx300s_right/gripper_link]
    - [vx300s_left/gripper_link, table]
    - [vx300s_right/gripper_link, table]
  workspace:
    # The floor is 2 cm under the table top: gym-aloha's grasps put the TCP (between the finger
    # pads) ~1 cm into it, so the fingertips press on the table as they close on the cube.
    left:  {min_xyz_m: [-0.60, 0.0, -0.02], max_xyz_m: [0.30, 1.0, 0.70]}
    right: {min_xyz_m: [-0.30, 0.0, -0.02], max_xyz_m: [0.60, 1.0, 0.70]}
ik:
  max_iterations: 1
  position_margin_rad: 0.02
  # The elbow stretches straight at 0.172 rad (a singularity); reaching for a target out of
  # range, the IK went through it (to -1.33) and the arm, halted at the singularity band, never
  # followed the hand back. The IK keeps to the home side (elbow 1.16).
  position_min_rad: [null, null, 0.27, null, null, null]
