# The cathode with both parameters (c, V) at once: D-, A-, E-optimal and trace designs, each linearised at every
# step around the information collected so far plus the previous plan's prediction (and the benchmark's
# information as prior, so the weights have the scale of the final experiment), against the polarization-curve
# benchmark and the paper's single-parameter designs (c: q_I = 0.06, V: q_I = 5e4), all 1560 samples long.
kind: multi
study: cathode_joint
description: >
  Cathode, parameters (c, V) jointly: D-, A-, E-optimal and trace designs against the polarization curve and the
  single-parameter designs of the paper study, over the same 1560 samples and limits.
model: {kind: cathode}
params: [c, V]
dt: 0.1
benchmark: {kind: polarization_curve}
reference: benchmark
controller: {q_R: 1.0, horizon: 50, r: auto, prior: benchmark, convexify: fold}
runs:
  - {name: single_c, criterion: trace, params: [c], q_I: 0.06}
  - {name: single_V, criterion: trace, params: [V], q_I: 2.5e+4}
  - {name: trace, criterion: trace, q_I: 0.06}
  - {name: D, criterion: D, q_I: 5.0e+6, r: spectral}
  - {name: A, criterion: A, q_I: 5.0e+6, r: spectral}
  - {name: E, criterion: E, q_I: 5.0e+6, r: spectral}
