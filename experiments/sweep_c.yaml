# Trade-off study for the nozzle coefficient c: a grid of the information weight q_I and the input-increment
# penalty r (absolute: for c, r_min = 0 at these weights, so every r > 0 gives a convex QP) over the full polarization-curve benchmark,
# undisturbed. Each point is compared with the benchmark; the figures show the Pareto front of FI gain against
# tracking RMSE, the gain over the q_I x r grid and the best run's trajectories.
study: sweep_c
description: >
  DOE MPC for c over the polarization-curve benchmark (1560 samples), undisturbed: q_I x r grid,
  r in absolute units (kPa^2 per A^2 of increment; r_min = 0 here).
controller: {param: c, q_R: 1.0, horizon: 50, sigma: 1000.0, solver: CLARABEL, convexify: fold}
outputs: {timeseries: true, figures: [pareto, heatmap, best], best_max_rmse_kpa: 3.0}
sweep:
  controller.q_I: [0.02, 0.05, 0.08, 0.1, 0.15, 0.2]
  controller.r: [auto, 0.1, 1.0, 10.0]
