# The offline optimum as the reference front of experiments/pareto.yaml: the most information at each tracking-RMSE
# target of the online front (the epsilon form, kept exactly), by majorise-minimise of convex problems over the whole
# 156 s experiment (hard amplitude, rate and pressure limits; the disturbance known in advance, an oracle). Every
# target starts from the benchmark, triangle waves at the rate limit and the online tangent designs of the same
# target (computed here too, so the table holds both), first with a small move penalty (r_homotopy), then without.
# `make reference` runs it (about half an hour on 2 cores); results/pareto_offline/ is committed. The offline V points
# are the four levels the independent optimum was measured at (0.52, 1.13, 2.36, 5.1 kPa) and the low end.
kind: pareto
study: pareto_offline
description: >
  Offline optimum (epsilon form: the most information within each tracking RMSE, majorise-minimise over the whole
  experiment, hard limits) against the online tangent designs at the same targets and the information ceiling, for
  V and c, undisturbed and with a -50 A step at 70 s.
q_R: 1.0
horizon: 50
reversal_starts: 0
pulse_starts: [2.0]
disturbances: [none, {t: 70.0, amplitude: -50.0}]
fronts:
  V:
    tangent_q_I: {max_rmse: [0.5, 0.52, 0.75, 1.13, 1.6, 2.36, 3.5, 5.1, 7.5]}
    tangent_r: [0.1, 0.3]
    tangent_horizon: [50, 100]
    multistart_q_I: {max_rmse: [1.1, 1.13]}
    multistart_r: [0.4]
    multistart_horizon: [100]
    offline_q_I: {max_rmse: [0.5, 0.52, 0.75, 1.13, 2.36, 5.1]}
    offline_r: [0.0]
  c:
    tangent_q_I: {max_rmse: [0.5, 1.1, 2.4, 5.1, 7.5]}
    tangent_r: [0.0]
    offline_q_I: {max_rmse: [0.5, 1.1, 2.4, 5.1, 7.5]}
    offline_r: [0.0]
offline: {reversals: [3, 4, 5], r_homotopy: [0.02], tol: 1.0e-6, max_iter: 100}
