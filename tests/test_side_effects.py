"""Importing the package and drawing its figures leave matplotlib's backend alone (a notebook keeps its own)."""

import subprocess
import sys

SCRIPT = """
import matplotlib
matplotlib.use("svg")
import doe_mpc_cvx as dmc
import doe_mpc_cvx.cli  # every study kind and its figures
model = dmc.CathodeModel()
res = dmc.run_closed_loop(model, dmc.DoeMpc(model, param="V", q_I=1e3, horizon=5), n_steps=20)
fig = res.plot()
assert type(fig).__name__ == "Figure", type(fig)
assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
import matplotlib.pyplot as plt
assert plt.get_fignums() == [], "the package's figures are not pyplot figures"
print("ok")
"""


def test_import_and_plot_keep_the_backend():
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
