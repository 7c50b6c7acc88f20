# Pareto study: tracking RMSE against the Fisher-information gain for V and c, undisturbed and with the -50 A step
# at 70 s, over the polarization-curve benchmark (1560 samples). Online methods: the paper's fold (r auto, over
# q_I), the tangent convexification (q_I x r, r absolute) and its multi-start variant (reversal_starts). The offline
# optimum over the whole experiment is the reference front of experiments/reference/pareto_offline.yaml (make
# reference: minutes, not seconds). Writes results/pareto/fronts.csv (one row per point), envelopes.csv,
# summary.md and fronts.png.
kind: pareto
study: pareto
description: >
  Online fronts of FI gain against tracking RMSE for V and c over the polarization-curve benchmark (1560 samples):
  the paper's fold, the tangent method and its multi-start variant, and the benchmark, undisturbed and with a
  -50 A step at 70 s.
q_R: 1.0
horizon: 50
reversal_starts: 3
disturbances: [none, {t: 70.0, amplitude: -50.0}]
fronts:
  V:
    fold_q_I: [1.0e+3, 1.0e+4, 2.5e+4]
    tangent_q_I: [30.0, 300.0, 500.0, 1000.0]
    tangent_r: [0.3]
    multistart_q_I: [60.0, 200.0]
    multistart_r: [0.3]
  c:
    fold_q_I: [0.02, 0.06, 0.2]
    tangent_q_I: [0.02, 0.06, 0.2]
    tangent_r: [0.0]
