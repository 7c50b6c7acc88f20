# The offline optimum as the reference front of experiments/pareto.yaml: one majorise-minimise iteration of convex
# QPs over the whole 156 s experiment (hard amplitude, rate and pressure limits; the disturbance known in advance,
# an oracle), from the benchmark and triangle-wave starts, for V and c, undisturbed and with the -50 A step.
# `make reference` runs it (several minutes on 2 cores); results/pareto_offline/ is committed.
kind: pareto
study: pareto_offline
description: >
  Offline optimum (majorise-minimise over the whole experiment, hard limits) against the benchmark, for V and c,
  undisturbed and with a -50 A step at 70 s.
q_R: 1.0
disturbances: [none, {t: 70.0, amplitude: -50.0}]
fronts:
  V:
    offline_q_I: [30.0, 100.0, 300.0, 1000.0]
    offline_r: [0.0]
  c:
    offline_q_I: [0.02, 0.06, 0.2]
    offline_r: [0.0]
offline: {reversals: [4], tol: 1.0e-6, max_iter: 30}
