# The paper's study (Du et al., IFAC 2023, section 3): the DOE MPC optimises the Fisher information of the nozzle
# coefficient c, then of the volume V, while tracking the pressure response of the polarization-curve benchmark,
# within the bench limits of eq. (23). Each run is compared with the benchmark of the same length under the same
# disturbance: undisturbed (the headline) and with the unknown -50 A input step at 70 s (robustness).
study: paper
description: >
  Paper study: DOE MPC for c and for V over the polarization-curve benchmark (1560 samples, 156 s),
  undisturbed and with a -50 A input step at 70 s unknown to the controller.
model: {}                      # CathodeModel defaults
benchmark: {high: 350.0, step: 50.0, dwell_s: 8.0, rate_per_s: 10.0}
limits: {u_min: 0.0, u_max: 350.0, du_dt_max: 10.0, y_min: 101325.0, y_max: 160000.0}
controller:
  q_R: 1.0                     # per kPa^2 of tracking error
  convexify: fold              # the paper's method: the information term folded into the Hessian
  r: auto                      # just above r_min, the smallest penalty that keeps the QP convex
  horizon: 50
  sigma: 1000.0                # Pa: q_I is per kPa^2 of relative sensitivity
  solver: CLARABEL
outputs: {timeseries: true, figures: [runs, paper, benchmark]}
runs:
  - controller: {param: c, q_I: 0.06}
  - controller: {param: V, q_I: 2.5e+4}
sweep:
  disturbance: [null, {t: 70.0, amplitude: -50.0}]
