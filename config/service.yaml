# The service on one robot PC. Paths are relative to this file.
robot_config: robots/piper.yaml
# What the drivers talk to: hardware (the robot file's buses), virtual (virtual devices in this
# process, through the real drivers and protocols), external (the virtual devices of an
# `adaptor sim` process), direct (in-process MuJoCo arms, no protocol).
devices: virtual
virtual:
  base_port: 47100          # `adaptor sim` serves arm i on 127.0.0.1:base_port + 10 i (+1 for Realman)
teleop:
  stale_input_s: 0.1        # MoveIt Servo's incoming_command_timeout: hold after 100 ms without input
  inbox_size: 64
  filter:
    position_noise_m: 0.001
    orientation_noise_rad: 0.005
    max_jump_m: 0.08        # a hand cannot move 8 cm between two samples at 60-90 Hz
    max_jump_rad: 0.6
    max_extrapolation_s: 0.05
    max_gap_s: 0.5
loop:
  statistics_window: 2000
  stagger_input: false      # true: arms take turns filtering new poses (bounds the worst tick, adds up to a period of latency)
  realtime:                 # controller/realtime.py; the systemd unit grants LimitRTPRIO=50
    priority: 50            # SCHED_FIFO priority of the loop and its feedback threads; null: the normal scheduler
    required: false         # true: refuse to start when the OS does not grant it (default: warn, status says)
    lock_memory: false      # mlockall the process (needs LimitMEMLOCK=infinity)
    cpus: []                # pin the loop's thread, e.g. [3] on a CPU isolated with isolcpus=3
    process_priority: null  # SCHED_RR for the service's other threads, below the loop (40 on a robot PC: README)
assist:
  policy: replay            # intent replay (the baseline); a trained run folder (adaptor train --out) replaces it
  queue: local              # tasks.sqlite in the data folder; `zenoh`: the fleet's queue on adaptor/fleet/tasks
