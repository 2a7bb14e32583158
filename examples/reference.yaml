# The reference trajectory of the paper comparison (docs/PAPER.md "Reference trajectory"): nine
# point-to-point moves with quintic time laws, 9.6 s in all (rotations from 4.85 s).
# theta in degrees; `rest` is the pause after a move (default 0.25 s, 0.05 s after the last).
# arrowd plans from the current pose, which must be X0 = (0, 0, -0.30, 0) (where homing ends):
# the first entry, a move to X0 itself, is the paper's 0.5 s of rest before move 1.
moves:
  - {to: [0.00, 0.00, -0.30, 0], duration: 0.25, rest: 0.25}   # 0.5 s at rest at X0
  - {to: [0.20, 0.00, -0.30, 0], duration: 0.6}
  - {to: [0.20, 0.06, -0.25, 0], duration: 0.5}
  - {to: [-0.20, 0.06, -0.25, 0], duration: 0.9}
  - {to: [-0.20, -0.06, -0.35, 0], duration: 0.5}
  - {to: [0.00, 0.00, -0.30, 0], duration: 0.6}
  - {to: [0.00, 0.00, -0.30, 15], duration: 0.6}
  - {to: [0.15, 0.03, -0.28, -15], duration: 0.9}
  - {to: [-0.15, -0.03, -0.32, 10], duration: 0.9}
  - {to: [0.00, 0.00, -0.30, 0], duration: 0.6, rest: 1.0}
