# A real cell: the reference robot (ARROW) on six CiA 402 linear-motor drives, one drive per CAN FD
# bus on SocketCAN can0..can5 (1 Mbit/s arbitration, 5 Mbit/s data), 5 kHz in real time.
# docs/real-cell.md walks through it: bring the interfaces up, `arrowd --config real-cell.yaml
# --check`, `--dump-drives`, first enable, first homing.  Every key is in docs/configuration.md.
# Units: SI everywhere (m, rad unless a key ends in _deg, s, N, kg); pose X = (x, y, z, theta).

# ---------------------------------------------------------------- the robot (your cell's numbers)
robot:
  kinematics: rail_arms               # carriages on rails parallel to x, fixed-length arms
  gravity_m_s2: 9.81
  home_pose: [0.0, 0.0, -0.30, 0.0]   # X0, where homing ends: x, y, z in m, theta in rad
  rails:                              # rail lines parallel to x, at (y, z)
    left:  {y_m: -0.35, z_m: 0.0}
    right: {y_m: 0.35, z_m: 0.0}
  rail_travel_m: [-1.35, 1.35]        # every carriage's travel along its rail (a joint_limit fault outside)
  # where each carriage's home switch rises, moving +x (true position along the rail): the machine's
  # calibration, measured once; homing sets each joint's offset from it
  home_switch_m: [-0.77200, 0.78230, -0.49239, -0.49199, -0.77210, 0.78218]
  carriage_length_m: 0.12
  carriage_min_gap_m: 0.20            # closest centre-to-centre distance of neighbours on a rail
  chains:                             # actuator i = chains[i-1]; attach_m in the platform frame
    - {rail: left,  arm: simple,        length_m: 0.96, attach_m: [ 0.10, -0.10, 0.00], branch: +1}
    - {rail: left,  arm: simple,        length_m: 0.96, attach_m: [-0.10, -0.10, 0.00], branch: -1}
    - {rail: left,  arm: parallelogram, length_m: 0.61, attach_m: [ 0.00, -0.10, 0.05], branch: +1}
    - {rail: right, arm: parallelogram, length_m: 0.61, attach_m: [ 0.00,  0.10, 0.05], branch: +1}
    - {rail: right, arm: simple,        length_m: 0.96, attach_m: [ 0.10,  0.10, 0.00], branch: +1}
    - {rail: right, arm: simple,        length_m: 0.96, attach_m: [-0.10,  0.10, 0.00], branch: -1}
  masses:
    carriage_kg: 9.7                  # actuator moving part + carriage
    platform_kg: 9.2
    platform_inertia_kg_m2: 0.15      # bare platform about z
    simple_arm_kg: 1.4
    parallelogram_kg: 2.2
  workspace:                          # every trajectory sample and target is checked against it
    x_m: [-0.40, 0.40]
    y_m: [-0.08, 0.08]
    z_m: [-0.40, -0.22]
    theta_deg: [-20.0, 20.0]
    max_condition: 12.0               # largest cond(J_m) allowed

# ---------------------------------------------------------------- the controller
control:
  output_unit_n: 10.0                 # newtons per controller output unit (the gains' unit)
  controller: extended_l1             # pd | l1 | extended_l1 | extended_l1_friction
  force_limit_n: 600.0                # saturation per drive; below every drive's max_force_n
  projection: true                    # remove internal forces (eq. 24)
  velocity_cutoff_hz: 1000.0
  pd: {kp: 170375.0, kd: 235.0}
  l1:
    lambda: 725.0
    a_m: -235.0
    theta_b: 35.0
    sigma_b: 35.0
    adaptation_gain: 1.0e6
    k: 5765.0
    q: 1.0
    filter_omega_n: 12.0
    filter_zeta: 0.7
  extended_l1:
    xi: [60.0, 100.0, 25.0, 60.0]

# ---------------------------------------------------------------- the cycle, in real time
loop:
  rate_hz: 5000                       # the SYNC rate
  pacing: realtime
  soft_plant: none                    # real drives
  cpus: [1]                           # the cycle process alone on CPU 1 (isolate it on a cell PC)
  priority: 80                        # SCHED_FIFO (the service grants CAP_SYS_NICE)
  lock_memory: true                   # mlockall (CAP_IPC_LOCK)
  spin_us: 80
  feedback_timeout_us: 50             # how long a cycle waits for a TPDO not in yet
  numba_cache_dir: /var/cache/arrowd  # compiled kernels, one version of the sources at a time

# ---------------------------------------------------------------- limits and reactions
safety:
  following_error_m: 0.002            # |q_d - q| window at rest ...
  following_error_per_speed_s: 0.005  # ... plus this many m per m/s of desired joint speed
  saturation_time_s: 0.05
  feedback_missing_cycles: 5
  overrun_limit: 250
  overrun_window_cycles: 5000
  max_joint_speed_m_s: 2.0
  max_joint_accel_m_s2: 40.0
  stop_decel_m_s2: 4.0                # the controlled stop's deceleration along the path
  start_tolerance_m: 0.001
  encoder_residual_m: 5.0e-5          # encoder consistency check (docs/faults.md)
  encoder_residual_cycles: 3

# ---------------------------------------------------------------- homing (all six together)
homing:
  approach_speed_m_s: 0.05            # the clear, the search, and between the latch pass's edges
  search_speed_m_s: 0.005             # the backoff after the clear
  latch_speed_m_s: 0.0004             # the crossing that latches the offsets
  backoff_m: 0.0004
  # max_travel_m and range_m: unset, the search is bounded by where robot: puts the switch edges
  # over the workspace (docs/real-cell.md "First homing"); set them only as tighter caps
  accel_m_s2: 0.5
  timeout_s: 60.0
  home_move_s: 1.0                    # the planned move to X0 once homed

# ---------------------------------------------------------------- the command socket and files
daemon:
  socket: /run/arrowd/arrowd.sock
  socket_mode: '0660'
  socket_group: arrowd                # members may command the robot
  readonly_group: arrowd-view         # members of both groups may only watch (status, subscribe)
  runs_dir: /var/lib/arrowd/runs      # recordings and the flight recorder's files
  flight_recorder_s: 3.0

# ---------------------------------------------------------------- the CAN buses
buses:
  master_node_id: 127                 # the master's heartbeat is 0x77F, watched by every drive
  master_heartbeat_ms: 20
  load_warning: 0.9                   # --check warns above 90 % (one FD drive per bus: 72-84 %)
  sdo_timeout_ms: 300
  boot_timeout_ms: 2000
  state_timeout_ms: 1000
  channels:                           # bring them up first: docs/install.md, "CAN interfaces"
    - {name: bus1, interface: socketcan, channel: can0, bitrate: 1000000, fd: true, data_bitrate: 5000000}
    - {name: bus2, interface: socketcan, channel: can1, bitrate: 1000000, fd: true, data_bitrate: 5000000}
    - {name: bus3, interface: socketcan, channel: can2, bitrate: 1000000, fd: true, data_bitrate: 5000000}
    - {name: bus4, interface: socketcan, channel: can3, bitrate: 1000000, fd: true, data_bitrate: 5000000}
    - {name: bus5, interface: socketcan, channel: can4, bitrate: 1000000, fd: true, data_bitrate: 5000000}
    - {name: bus6, interface: socketcan, channel: can5, bitrate: 1000000, fd: true, data_bitrate: 5000000}

# ---------------------------------------------------------------- the drives
drives:
  eds: arrow-drive.eds                # your vendor's EDS, next to this file
  defaults:                           # every axis, unless the axis says otherwise
    # units: position m = direction x counts / counts_per_m; force N = per mille x rated_force_n / 1000
    counts_per_m: 1.0e7               # encoder: 0.1 um per count
    direction: 1                      # +1 or -1: the drive's positive direction along the rail's +x
    polarity: normal                  # 0x607E where the drive has it (normal | inverted), else the conversion's sign
    rated_force_n: 200.0              # 0x6076; the target force 0x6071 is per mille of it
    max_force_n: 650.0                # 0x6072: the drive's own clip, above control.force_limit_n
    # identity checked against 0x1018 at boot (any subset): a wrong drive on a node stops the start
    identity: {vendor_id: 0x00000A77, product_code: 0x00415257, revision: 0x00010000}
    # limits inside the drive (active once homed)
    position_limits_m: [-1.35, 1.35]  # 0x607D
    following_error_window_m: 0.005   # 0x6065
    quick_stop_decel_m_s2: 20.0       # 0x6085
    quick_stop_option: 6              # 0x605A: quick-stop ramp, stay in QUICK STOP ACTIVE
    # the drives' own homing objects (arrowd homes the six together itself; method 37 keeps them
    # on the current position; homing_method: null leaves all four out, for a drive without them)
    homing_method: 37                 # 0x6098
    homing_speeds_m_s: [0.02, 0.005]  # 0x6099:01/02
    homing_accel_m_s2: 0.5            # 0x609A
    home_offset_m: 0.0                # 0x607C
    # supervision both ways
    heartbeat_ms: 50                  # 0x1017: the drive's heartbeat
    heartbeat_timeout_ms: 150         # the master declares a drive lost after this
    master_timeout_ms: 100            # 0x1016:01: the drive declares the master lost after this ...
    abort_connection: quick_stop      # ... and then does this (0x6007)
    # the home switch: its bit of 0x60FD (digital inputs, mapped into a TPDO) and its active level
    home_switch: {object: 0x60FD, bit: 2, active: high}
    # the cyclic frames: controlword + target force in; statusword + position + digital inputs
    # (the home switch) out, one 12-byte FD frame
    rpdos: [{number: 1, objects: [0x6040, 0x6071]}]
    tpdos: [{number: 1, objects: [0x6041, 0x6064, 0x60FD], every: 1}]
  axes:                               # one per chain, in the order of robot.chains
    - {name: q1, node_id: 1, bus: bus1, dcf: real-cell-params.txt}   # vendor parameters
    - {name: q2, node_id: 2, bus: bus2, dcf: real-cell-params.txt}
    - {name: q3, node_id: 3, bus: bus3, dcf: real-cell-params.txt}
    - {name: q4, node_id: 4, bus: bus4, dcf: real-cell-params.txt}
    - {name: q5, node_id: 5, bus: bus5, dcf: real-cell-params.txt}
    - {name: q6, node_id: 6, bus: bus6, dcf: real-cell-params.txt}
