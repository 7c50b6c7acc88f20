# Trade-off study for the volume V: a grid of the information weight q_I and the input-increment
# penalty r (as multiples of r_min, so that every point is a convex QP) over the full polarization-curve benchmark,
# undisturbed. Each point is compared with the benchmark; the figures show the Pareto front of FI gain against
# tracking RMSE, the gain over the q_I x r grid and the best run's trajectories.
study: sweep_V
description: >
  DOE MPC for V over the polarization-curve benchmark (1560 samples), undisturbed: q_I x r grid,
  r as multiples of r_min (auto = 1.001 r_min): the gain needs r very close to r_min.
controller: {param: V, q_R: 1.0, horizon: 50, sigma: 1000.0, solver: CLARABEL, convexify: fold}
outputs: {timeseries: true, figures: [pareto, heatmap, best], best_max_rmse_kpa: 5.0}
sweep:
  controller.q_I: [1.0e+2, 1.0e+3, 3.0e+3, 1.0e+4, 2.0e+4, 3.0e+4, 5.0e+4, 1.0e+5]
  controller.r: [auto, {r_min_factor: 1.01}, {r_min_factor: 1.02}, {r_min_factor: 1.05}]
