# The ALOHA bimanual ViperX on its virtual DYNAMIXEL devices, in gym-aloha's Transfer Cube scene,
# running queued tasks with the shipped Adaptor policy. Paths are relative to this file.
#   adaptor serve --config config/aloha-sim.yaml
# Each assisted task is judged by the scene itself (the cube held by the left gripper, off the
# table), not by an operator's confirmation. A hand-over recorded through Cartesian teleop does
# not work yet: the ViperX wrist singularity band slows and halts teleop, which leaves the right
# arm behind the demonstration, a state the policy was not trained on (README). Handed over
# in joint space, the policy finishes 20 of 20 tasks (python bench/assist.py --seeds 20).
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
  ensemble_m: 0.01          # average overlapping chunks (ACT): smooths the sampled chunks' jitter
                            # and the jumps where chunks meet, which the monitor's jerk limit clamps
  max_task_s: 20.0
