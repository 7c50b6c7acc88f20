# Validation study (issue 5): do the designed experiments identify c and V better, by the factor their Fisher
# information promises? Each experiment (benchmark, DOE MPC for c and for V, classic excitations) has the
# benchmark's length (1560 samples) and respects the bench limits; 200 noisy repetitions of each are identified by
# output-error least squares and compared with the Cramer-Rao bound; every information is also shown as a fraction
# of the information ceiling. Mismatch: the V design built on the nominal guess runs on plants with V -30 % / +30 %,
# the c design on plants with c -30 % / +30 %, each next to the oracle design (controller built on the true plant)
# and an adaptive design that re-estimates (c, V) from the noisy pressure every 10 s.
kind: validation
study: validation
description: >
  Identification from noisy experiments (sigma = 100 Pa), classic excitations under the same limits,
  the information ceiling, plant-model mismatch and adaptive design.
model: {}                      # CathodeModel defaults
benchmark: {high: 350.0, step: 50.0, dwell_s: 8.0, rate_per_s: 10.0}
limits: {u_min: 0.0, u_max: 350.0, du_dt_max: 10.0, y_min: 101325.0, y_max: 160000.0}
controller: {q_R: 1.0, r: auto, horizon: 50, sigma: 1000.0, solver: CLARABEL, convexify: fold}
sigma: 100.0                   # Pa, pressure-measurement noise of the identification
monte_carlo: {n_realisations: 200, seed: 20230707, guess_spread: 0.3, chunk_size: 25}
designs:
  - {signal: polarization, name: polarization}
  - {signal: doe, name: doe_c, param: c, q_I: 0.06}
  - {signal: doe, name: doe_V, param: V, q_I: 2.5e+4}
  - {signal: prbs, name: prbs, low: 100.0, high: 300.0, bit_s: 4.0, seed: 1}
  - {signal: aprbs, name: aprbs, low: 50.0, high: 350.0, min_hold_s: 2.0, max_hold_s: 10.0, seed: 2}
  - {signal: multisine, name: multisine, low: 50.0, high: 350.0, f_min_hz: 0.01, f_max_hz: 0.1, n_tones: 10}
  - {signal: chirp, name: chirp, low: 50.0, high: 350.0, f0_hz: 0.005, f1_hz: 0.2}
mismatch:
  cases:
    - {design: doe_V, plant: {V: 0.007}}
    - {design: doe_V, plant: {V: 0.013}}
    - {design: doe_c, plant: {c: 3.2655e-7}}
    - {design: doe_c, plant: {c: 6.0645e-7}}
  adaptive: true
  update_every_s: 10.0
ceiling: {n_random_starts: 2, seed: 0}
