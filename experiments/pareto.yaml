# Pareto study: tracking RMSE against the Fisher-information gain for V and c, undisturbed and with the -50 A step
# at 70 s. Methods: the paper's fold (r auto, over q_I), the tangent convexification (q_I x r, r absolute), the
# offline optimum over the whole experiment (hard limits, the disturbance known in advance) and the benchmark.
# Writes results/pareto/fronts.csv (one row per point), envelopes.csv, summary.md and fronts.png.
kind: pareto
study: pareto
description: >
  Fronts of FI gain against tracking RMSE for V and c over the polarization-curve benchmark (1560 samples):
  fold, tangent, offline optimum and benchmark, undisturbed and with a -50 A step at 70 s.
q_R: 1.0
horizon: 50
disturbances: [none, {t: 70.0, amplitude: -50.0}]
fronts:
  V:
    fold_q_I: [1.0e+3, 1.0e+4, 5.0e+4]
    tangent_q_I: [300.0, 1000.0]
    tangent_r: [1.0, 10.0]
    offline_q_I: [100.0, 1000.0]
    offline_r: [0.0]
  c:
    fold_q_I: [0.02, 0.1, 0.2]
    tangent_q_I: [0.05, 0.2]
    tangent_r: [0.1, 1.0]
    offline_q_I: [0.05, 0.2]
    offline_r: [0.0]
offline: {reversals: [4], tol: 1.0e-6, max_iter: 30}
