# ARROW reference robot (docs/GEOMETRY.md) and its controller.
# Units: SI everywhere (m, rad unless a key says _deg, s, N, kg).  Pose X = (x, y, z, theta).
# Replace the robot section with the real cell's numbers; no code changes are needed.

robot:
  kinematics: rail_arms          # carriages on rails parallel to x, fixed-length arms to the platform
  gravity_m_s2: 9.81
  home_pose: [0.0, 0.0, -0.30, 0.0]   # X0: x, y, z in m, theta in rad
  rails:                              # rail lines parallel to x, at (y, z)
    left:  {y_m: -0.35, z_m: 0.0}
    right: {y_m: 0.35, z_m: 0.0}
  rail_travel_m: [-1.35, 1.35]        # soft limits of every carriage along its rail
  # where each carriage's home switch rises (true position, moving +x): 5 mm beyond q(X0), with
  # the scatter of a real mounting; the soft plant and the homing sequence both read this one value
  home_switch_m: [-0.77200, 0.78230, -0.49239, -0.49199, -0.77210, 0.78218]
  carriage_length_m: 0.12             # body length of one carriage along x
  carriage_min_gap_m: 0.20            # minimum centre-to-centre distance of neighbours on a rail
  chains:                             # actuator i = chains[i-1]; attach_m in the platform frame
    - {rail: left,  arm: simple,        length_m: 0.96, attach_m: [ 0.10, -0.10, 0.00], branch: +1}
    - {rail: left,  arm: simple,        length_m: 0.96, attach_m: [-0.10, -0.10, 0.00], branch: -1}
    - {rail: left,  arm: parallelogram, length_m: 0.61, attach_m: [ 0.00, -0.10, 0.05], branch: +1}
    - {rail: right, arm: parallelogram, length_m: 0.61, attach_m: [ 0.00,  0.10, 0.05], branch: +1}
    - {rail: right, arm: simple,        length_m: 0.96, attach_m: [ 0.10,  0.10, 0.00], branch: +1}
    - {rail: right, arm: simple,        length_m: 0.96, attach_m: [-0.10,  0.10, 0.00], branch: -1}
  masses:                             # paper Table 1 (our reading); arm masses split in halves (hyp. 2)
    carriage_kg: 9.7                  # actuator moving part + carriage
    platform_kg: 9.2
    platform_inertia_kg_m2: 0.15      # bare platform about z; arm half-masses are added at their radius
    simple_arm_kg: 1.4
    parallelogram_kg: 2.2
  workspace:
    x_m: [-0.40, 0.40]
    y_m: [-0.08, 0.08]
    z_m: [-0.40, -0.22]
    theta_deg: [-20.0, 20.0]
    max_condition: 12.0               # cond(J_m), theta in rad; 9.2..10.1 inside the box

control:
  # One controller output unit is output_unit_n newtons (docs/PAPER.md "Units of the gains": an inference,
  # not a statement of the paper; with 10 N the Table 2 gains reproduce the paper's L1 row).
  output_unit_n: 10.0
  controller: extended_l1             # pd | l1 | extended_l1 | extended_l1_friction
  force_limit_n: 600.0                # saturation per drive after the projection (eq. 24)
  projection: true                    # eq. 24: remove internal forces
  velocity_cutoff_hz: 1000.0          # qdot = low-passed difference of the quantised positions
  pd:                                 # the baseline; A_m r of Table 2 as a PD (in output units)
    kp: 170375.0                      # 235 * 725
    kd: 235.0
  l1:                                 # Table 2
    lambda: 725.0
    a_m: -235.0                       # A_m = a_m * I6
    theta_b: 35.0
    sigma_b: 35.0
    adaptation_gain: 1.0e6            # Sigma
    k: 5765.0                         # K = k * I6
    q: 1.0                            # Q = q * I6; P solves A_m^T P + P A_m = -Q
    filter_omega_n: 12.0              # C(s) = w^2 / (s^2 + 2 zeta w s + w^2) = 144/(s^2 + 16.8 s + 144)
    filter_zeta: 0.7
    rt_norm: current                  # current | running_max | window (docs/controllers.md)
    rt_window_s: 0.05                 # used by rt_norm: window
    projection_epsilon: 0.1           # smooth projection's boundary layer (not in the paper)
    filter_method: zoh                # C(s) discretisation: zoh (exact for held inputs) | tustin
  extended_l1:
    xi: [60.0, 100.0, 25.0, 60.0]     # tuned on the plant (docs/controllers.md); Table 2 prints diag(1, 1, 1, 0.005)
  extended_l1_friction:               # beyond the paper: eq. 19's regressor + viscous and Coulomb columns
    xi: [50.0, 100.0, 25.0, 60.0, 3000.0, 100.0]  # m_as, m_ap, m_p, I_p, viscous, Coulomb (output units;
                                                  # from bench/tune_xi.py, docs/controllers.md)
    smoothing_m_s: 1.0e-3             # the Coulomb column is tanh(qdot_d / smoothing_m_s)
  estimate_bounds:                    # Theta_hat of both extended controllers, kept inside by projection
    mass_factor: 3.0                  # masses and inertia in [0, 3 x the model's value]
    viscous_max_n_s_per_m: 100.0      # viscous friction in [0, 100] N s/m
    coulomb_max_n: 25.0               # Coulomb friction in [0, 25] N

plant:                                # the software plant (sim_plant.dynamics); every key optional
  # defaults: docs/PAPER.md "What the software plant must add"; each effect can be switched off
  seed: 1                             # encoder noise and random offsets
  initial_pose: null                  # null: robot.home_pose
  substeps: 1                         # RK4 steps per 200 us plant step (2 changes RMS by < 1 %)
  viscous_friction: {enabled: true, n_s_per_m: 20.0}
  coulomb_friction: {enabled: true, force_n: 5.0, smoothing_m_s: 1.0e-3}   # F_c tanh(qdot / v_s)
  force_ripple: {enabled: true, amplitude_n: 2.0, period_m: 0.024}
  current_loop: {enabled: true, time_constant_s: 2.0e-4}                  # first-order lag
  force_quantisation: {enabled: true, rated_force_n: 200.0}               # 1 unit = rated / 1000
  encoder: {quantisation: true, resolution_m: 1.0e-7, noise_counts: 0.0, offsets_m: random,
            offset_range_m: 0.03}     # offsets_m: random (seeded) | zero | [6 values]
  brake: {force_n: 300.0, stiffness_n_per_m: 1.0e6, damping_n_s_per_m: 5.0e3}
  payload: {mass_kg: 0.0, at_s: 0.0}  # platform mass step (0: none)

buses:                                # CAN buses of the CANopen path (drivers/, docs/CANOPEN.md)
  master_node_id: 127                 # the master's heartbeat: 0x77F, watched by every drive (0x1016)
  master_heartbeat_ms: 20
  load_warning: 0.8                   # arrowd --check warns above 80 % (refuses above 100 %)
  channels:                           # interface: virtual | socketcan (can0, vcan0) | udp_multicast
    - {name: arrow0, interface: virtual, channel: arrow0, bitrate: 1000000, fd: false, record: null}

drives:                               # six CiA 402 linear-motor drives (config/arrow-drive.eds)
  eds: arrow-drive.eds                # next to this file, else the shipped one; a real drive's EDS replaces it
  # a real cell also names, per axis or in defaults, identity: {vendor_id, product_code, revision}
  # (checked against 0x1018) and dcf: FILE (vendor parameters), docs/real-cell.md
  defaults:
    counts_per_m: 1.0e7               # encoder: 0.1 um per count (plant.encoder.resolution_m)
    rated_force_n: 200.0              # 0x6076 (mN); 0x6071 target force is per mille of it
    max_force_n: 650.0                # 0x6072, above control.force_limit_n
    position_limits_m: [-1.35, 1.35]  # 0x607D, active once the drive is homed
    quick_stop_option: 6              # 0x605A: stop, stay in QUICK STOP ACTIVE
    abort_connection: quick_stop      # 0x6007: on losing the master's heartbeat
    heartbeat_ms: 50                  # 0x1017
    heartbeat_timeout_ms: 150         # the master declares a drive lost after this
    master_timeout_ms: 100            # 0x1016: the drive declares the master lost after this
    homing_method: 37                 # 0x6098: home on the current position
    rpdos: [{number: 1, objects: [0x6040, 0x6071]}]        # controlword + target force: 4 bytes
    tpdos: [{number: 1, objects: [0x6041, 0x6064]},        # statusword + position: 6 bytes
            {number: 2, objects: [0x60FD]}]                 # digital inputs (home switch): 4 bytes
  axes:
    - {name: q1, node_id: 1, bus: arrow0}
    - {name: q2, node_id: 2, bus: arrow0}
    - {name: q3, node_id: 3, bus: arrow0}
    - {name: q4, node_id: 4, bus: arrow0}
    - {name: q5, node_id: 5, bus: arrow0}
    - {name: q6, node_id: 6, bus: arrow0}
