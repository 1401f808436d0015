# The ALOHA bimanual ViperX on its virtual DYNAMIXEL devices, in gym-aloha's Transfer Cube scene,
# running queued tasks with the shipped Adaptor policy. Paths are relative to this file.
#   adaptor serve --config config/aloha-sim.yaml
# Each assisted task is judged by the scene itself (the cube held by the left gripper, off the
# table), not by an operator's confirmation. Not yet working end to end: a hand-over recorded
# through Cartesian teleop leaves the right arm behind the demonstration (the ViperX wrist
# singularity band slows and halts teleop), a state the policy was not trained on (README).
robot_config: robots/aloha.yaml
devices: virtual
virtual:
  task: transfer_cube       # the cube's pose is drawn with gym-aloha's sampler from `seed`
  seed: 100000
teleop:
  stale_input_s: 0.1
  inbox_size: 64
recording:
  intent_source: commanded  # the policy was trained on commanded intents (adaptor train)
assist:
  policy: ../policies/checkpoints/transfer_cube
  queue: local
  replan_steps: 10          # 0.2 s of each 50-action chunk at 50 Hz (adaptor eval's default)
  max_task_s: 20.0
