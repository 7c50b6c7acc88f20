# The quadruple-tank process (Johansson 2000): two pumps, two measured lower levels, Torricelli outflows. The DOE MPC
# designs D-, A- and E-optimal experiments for the four outlet areas and both valve ratios while holding the levels at the
# operating point P-, on the nonlinear plant (successive linearisation), against a classic excitation (random steps
# at the pumps' slew rate, amplitude halved until the open-loop levels stay within 4-19 cm) of the same length.
kind: multi
study: quadtank
description: >
  Quadruple tank, six parameters (a1..a4, gamma1, gamma2): D-, A- and E-optimal designs on the nonlinear plant
  against a classic random-step excitation of the same length (600 s) and limits (pumps 0.5-6 V at 0.1 V/s, levels 4-19 cm).
model: {kind: quadtank}
params: [a1, a2, a3, a4, gamma1, gamma2]
dt: 1.0
n_steps: 600
benchmark: {kind: random_steps, seed: 0, min_dwell_s: 20.0, max_dwell_s: 80.0}
reference: operating_point
controller: {q_R: 1.0, horizon: 20, r: spectral, prior: benchmark, convexify: fold}
runs:
  - {name: D, criterion: D, q_I: 300.0}
  - {name: D_strong, criterion: D, q_I: 1000.0}
  - {name: A, criterion: A, q_I: 3000.0}
