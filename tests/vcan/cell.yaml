# config/vcan.yaml as the vcan tier runs it: the plant starts 4.4 mm short of the home switches and
# homing searches and latches fast, so homing takes about 1600 cycles (plant time 0.32 s) instead of
# some 8000 (the guest runs a few dozen lockstep cycles a second); the wall-clock start-up bounds
# are wide (a process's imports take tens of seconds there).  Everything else is the cell's.
include: ../../config/vcan.yaml

loop:
  start_timeout_s: 600
  reply_timeout_s: 120
homing:
  search_speed_m_s: 0.03
  latch_speed_m_s: 0.02
  accel_m_s2: 1.0
  home_move_s: 0.04
plant:
  initial_pose: [0.0044, 0.0, -0.30, 0.0]
buses:
  sdo_timeout_ms: 20000
  boot_timeout_ms: 60000
  state_timeout_ms: 60000
daemon:
  socket: /tmp/arrowd-vcan-test.sock
