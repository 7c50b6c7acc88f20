# Pareto study: tracking RMSE against the Fisher-information gain for V and c, undisturbed and with the -50 A step
# at 70 s, over the polarization-curve benchmark (1560 samples). The points are placed by tracking-RMSE target
# ({max_rmse: [...]}: the largest q_I whose closed loop tracks within each target), for the paper's fold (r auto)
# and the tangent convexification (r absolute; for V at prediction horizons of 50 and 100 samples), and for V near
# 1.1 kPa the tangent method with pulse starts (multistart: two more linearisation points per step, a 2 s rise
# at the rate limit and back, which let a step begin the excitations the shifted plan misses). Each parameter and
# disturbance also has its information ceiling (the information no admissible input exceeds). The offline optimum
# over the whole experiment is the reference front of experiments/reference/pareto_offline.yaml (make reference:
# minutes, not seconds). Writes results/pareto/fronts.csv (one row per point), envelopes.csv, summary.md and
# fronts.png.
kind: pareto
study: pareto
description: >
  Online fronts of FI gain against tracking RMSE for V and c over the polarization-curve benchmark (1560 samples):
  the paper's fold and the tangent method at RMSE targets from 0.5 to 7.5 kPa, the benchmark and the information
  ceiling, undisturbed and with a -50 A step at 70 s.
q_R: 1.0
horizon: 50
reversal_starts: 0
pulse_starts: [2.0]
disturbances: [none, {t: 70.0, amplitude: -50.0}]
fronts:
  V:
    fold_q_I: {max_rmse: [0.5, 0.75, 1.1, 1.6, 2.4, 3.5, 5.1, 7.5]}
    tangent_q_I: {max_rmse: [0.5, 0.52, 0.75, 1.1, 1.13, 1.6, 2.36, 2.4, 3.5, 5.1, 7.5]}
    tangent_r: [0.1, 0.3]
    tangent_horizon: [50, 100]
    multistart_q_I: {max_rmse: [1.1, 1.13]}
    multistart_r: [0.4]
    multistart_horizon: [100]
  c:
    fold_q_I: {max_rmse: [0.5, 0.75, 1.1, 1.6, 2.4, 3.5, 5.1, 7.5]}
    tangent_q_I: {max_rmse: [0.5, 0.75, 1.1, 1.6, 2.4, 3.5, 5.1, 7.5]}
    tangent_r: [0.0]
