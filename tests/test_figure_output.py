"""A study figure is drawn once when saved, and its PNG is the one ``savefig`` writes by itself (without
metadata)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from doe_mpc_cvx.plots import DPI, plot_heatmap, plot_pareto
from doe_mpc_cvx.studies.outputs import write_png


def _figures():
    rmse, gain = np.array([1.0, 2.0, 3.0, 4.0]), np.array([10.0, 30.0, 20.0, 50.0])
    yield lambda: plot_pareto(rmse, gain, ["r = 1", "r = 1", "r = 2", "r = 2"], np.array([1.0, 2.0, 3.0, 4.0]), "V")
    yield lambda: plot_heatmap(np.array([[1.0, np.nan], [2.5, -3.0]]), ["1e3", "1e4"], ["auto", "0.1"],
                               ("controller.q_I", "controller.r"), "V, none")  # with a colorbar


def test_a_saved_figure_is_drawn_once_with_the_pixels_savefig_gives(tmp_path, monkeypatch):
    draws = []
    draw = Figure.draw

    def counted(self, renderer):
        draws.append(self)
        return draw(self, renderer)

    for i, make in enumerate(_figures()):
        reference = tmp_path / f"reference_{i}.png"
        make().savefig(reference, dpi=DPI, format="png", metadata={"Software": None})  # a layout draw, then the drawing
        monkeypatch.setattr(Figure, "draw", counted)
        draws.clear()
        fig = make()
        write_png(fig, tmp_path / f"figure_{i}.png")
        monkeypatch.setattr(Figure, "draw", draw)
        assert draws == [fig]
        assert (tmp_path / f"figure_{i}.png").read_bytes() == reference.read_bytes()
