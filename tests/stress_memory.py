"""Peak memory of one long closed loop (daqp backend, constant reference): ``python stress_memory.py N_STEPS``.

Prints ``n_steps peak_rss_mb tracemalloc_peak_mb result_mb failures`` on one line. Run in a fresh process so that
the peak RSS is this run's.
"""

import resource
import sys
import tracemalloc

import numpy as np

import doe_mpc_cvx as dmc

n_steps = int(sys.argv[1])
model = dmc.CathodeModel()
ctrl = dmc.DoeMpc(model, param="V", q_I=2.5e4, horizon=50, backend="daqp", convexify="fold")
reference = np.tile(dmc.benchmark_reference(model, 0.1), n_steps // 1560 + 1)[:n_steps]  # repeated benchmark
tracemalloc.start()
res = dmc.run_closed_loop(model, ctrl, reference=reference)
_, traced_peak = tracemalloc.get_traced_memory()
arrays = sum(np.asarray(getattr(res, name)).nbytes for name in ("u_cmd", "u", "y", "y_ref", "psi", "slack_kpa",
                                                               "solve_times_s", "r"))
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(n_steps, f"{rss:.1f}", f"{traced_peak / 2**20:.2f}", f"{arrays / 2**20:.2f}", res.solver_failures)
