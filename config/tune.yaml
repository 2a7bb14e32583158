# The soft-plant cell of sim.yaml with a tune: section, for arrow-tune (docs/tuning.md):
#   arrow-tune --config config/tune.yaml --controller extended_l1_friction \
#              --trajectory examples/reference.yaml examples/short.csv --trials 24 --out runs/tune
# Each trial homes the soft plant once per plant (the nominal one, then each variation), holds X0
# for 2 s and runs the trajectories in the order given; its score is the mean RMS_J of every run.
include: sim.yaml

tune:
  parameters:                          # dotted key paths of this configuration; [i]: one element
    control.extended_l1_friction.xi[4]: {low: 100.0, high: 10000.0, log: true}   # viscous
    control.extended_l1_friction.xi[5]: {low: 10.0, high: 1000.0, log: true}     # Coulomb
    control.l1.filter_omega_n: {low: 4.0, high: 40.0}
    control.l1.lambda: {low: 400.0, high: 1500.0}
  variations:                          # plants every trial must survive (beside the nominal one)
    # 2 kg more on the platform during the reference trajectory: the plant's time counts from its
    # start, homing included (homing ends near 4.6 s, the first run starts 2 s later)
    - {plant.payload.mass_kg: 2.0, plant.payload.at_s: 10.0}
