"""The cell the arrow-tune tests study (docs/tuning.md's walk-through): the shipped soft plant
with a quicker homing and two parameters to tune."""

CELL = """include: sim.yaml
homing: {search_speed_m_s: 0.02, latch_speed_m_s: 0.002, home_move_s: 0.3}
tune:
  parameters:
    control.extended_l1.xi[0]: {low: 10.0, high: 200.0, log: true}
    control.l1.filter_omega_n: {low: 6.0, high: 30.0}
"""
