"""The validation study: schema, adaptive design, the retune hook and a small end-to-end run through the CLI."""

from __future__ import annotations

import pickle
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

import doe_mpc_cvx as dmc
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.studies.validation import _ClosedLoop, _Study, run_adaptive
from doe_mpc_cvx.studies.validation_config import load_validation_config, validation_from_dict

ROOT = Path(__file__).resolve().parents[1]

SMALL = """
kind: validation
study: small
benchmark: {high: 70.0, step: 10.0, dwell_s: 1.0, rate_per_s: 10.0}
controller: {horizon: 10}
sigma: 100.0
monte_carlo: {n_realisations: 6, seed: 1, chunk_size: 3, workers: 1}
designs:
  - {signal: polarization}
  - {signal: doe, name: doe_V, param: V, q_I: 5.0e+4}
  - {signal: prbs, low: 50.0, high: 80.0, bit_s: 1.0}
  - {signal: aprbs, low: 40.0, high: 80.0, min_hold_s: 0.5, max_hold_s: 2.0}
  - {signal: multisine, low: 40.0, high: 80.0, f_min_hz: 0.1, f_max_hz: 1.0, n_tones: 5}
  - {signal: chirp, low: 40.0, high: 80.0, f0_hz: 0.1, f1_hz: 2.0}
mismatch:
  cases: [{design: doe_V, plant: {V: 0.013}}]
  update_every_s: 2.0
ceiling: {n_random_starts: 1}
"""


def test_shipped_study_file_is_valid() -> None:
    cfg = load_validation_config(ROOT / "experiments" / "validation.yaml")
    assert cfg.monte_carlo.n_realisations == 200
    assert {d.signal for d in cfg.designs} == {"polarization", "doe", "prbs", "aprbs", "multisine", "chirp"}
    assert cfg.sigma == 100.0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("kind: validation\nstudy: x\n", "designs: Field required"),
        ("kind: validation\nstudy: x\ndesigns: [{signal: prbs}]\n", "must include the benchmark"),
        ("kind: validation\nstudy: x\ndesigns: [{signal: polarization}, {signal: polarization}]\n", "used twice"),
        ("kind: validation\nstudy: x\ndesigns: [{signal: polarization}]\nmismatch: {cases: [{design: d, plant: {}}]}",
         "is not a doe design"),
        ("kind: validation\nstudy: x\ndesigns: [{signal: polarization}]\nsigma: -1\n", "sigma = -1"),
        ("kind: validation\nstudy: x\ndesigns: [{signal: sine}]\n", "designs.0"),
        ("kind: validation\nstudy: x\ndesigns: [{signal: polarization}]\nextra: 1\n", "extra"),
        ("kind: validation\nstudy: [x\n", "YAML syntax error"),
        ("kind: validation\nstudy: x\ndesigns: [{signal: polarization}]\ncontroller: {q_I: 3.0}\n",
         "controller.q_I = 3.0: a validation study weighs each DOE design itself: give q_I under designs (signal: "
         "doe)"),
    ],
)
def test_config_errors_are_one_line(tmp_path, text, message) -> None:
    path = tmp_path / "v.yaml"
    path.write_text(text)
    with pytest.raises(dmc.ConfigError) as info:
        load_validation_config(path)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_retune_with_an_unchanged_model_reproduces_the_plain_closed_loop() -> None:
    """The hook's replay of the sensitivity model is exact: swapping in an identical controller changes nothing."""
    model = dmc.CathodeModel()
    ref = dmc.output_response(model, dmc.polarization_curve(model)[:120], 0.1)
    plain = dmc.run_closed_loop(model, dmc.DoeMpc(model, "V", q_I=5e4, convexify="fold"), reference=ref)
    swaps: list[int] = []

    def retune(k: int, u: np.ndarray, y: np.ndarray) -> dmc.DoeMpc | None:
        assert u.shape == y.shape == (k,)
        if k % 7:
            return None
        swaps.append(k)
        return dmc.DoeMpc(model, "V", q_I=5e4, convexify="fold")

    tuned = dmc.run_closed_loop(model, dmc.DoeMpc(model, "V", q_I=5e4, convexify="fold"), reference=ref, retune=retune)
    assert len(swaps) == 18
    np.testing.assert_allclose(tuned.u, plain.u, atol=1e-5)


def test_adaptive_design_learns_the_true_plant() -> None:
    model = dmc.CathodeModel()
    plant = model.with_parameters(V=0.013, c=5.0e-7)
    ref = dmc.output_response(model, dmc.polarization_curve(model)[:200], 0.1)
    out = run_adaptive(model, plant, lambda m: dmc.DoeMpc(m, "V", q_I=5e4, convexify="fold"), ref, 200, sigma=10.0,
                       update_every_s=5.0, seed=3)
    assert [k for k, _, _ in out.history] == [50, 100, 150]
    _, c, v = out.history[-1]
    assert c == pytest.approx(plant.c, rel=1e-3)
    assert v == pytest.approx(plant.V, rel=0.02)


def test_small_study_through_the_cli(tmp_path) -> None:
    path = tmp_path / "small.yaml"
    path.write_text(SMALL)
    assert main(["run", str(path), "--out", str(tmp_path / "results"), "--quiet", "--jobs", "1"]) == 0
    folder = tmp_path / "results" / "small"
    table = pd.read_csv(folder / "summary.csv")
    assert list(table["design"]) == ["polarization", "doe_V", "prbs", "aprbs", "multisine", "chirp",
                                     "polarization", "doe_V guess", "doe_V oracle", "doe_V adaptive"]
    assert set(table["plant"]) == {"nominal", "V=0.013"}
    assert (table["limit_violation_a"] <= 1e-9).all()
    for p in ("c", "V"):
        assert (table[f"achieved_over_ceiling_{p}"] <= 1 + 1e-9).all()
        bench = table[table["design"] == "polarization"]
        np.testing.assert_allclose(bench[f"fisher_gain_{p}_pct"], 0.0, atol=1e-9)
        np.testing.assert_allclose(bench[f"std_{p}_vs_polarization"], 1.0)
    doe = table[table["design"] == "doe_V"].iloc[0]
    assert doe["fisher_gain_V_pct"] > 0
    for name in ("summary.md", "experiments.csv", "identification.png", "estimates.png", "excitations.png",
                 "ceiling.png"):
        assert (folder / name).stat().st_size > 0, name
    assert "achieved_over_ceiling_V" in (folder / "summary.md").read_text()
    # a rerun reuses the cached closed loops and Monte Carlo chunks and gives the same table
    assert main(["run", str(path), "--out", str(tmp_path / "results"), "--quiet", "--jobs", "1"]) == 0
    pd.testing.assert_frame_equal(pd.read_csv(folder / "summary.csv"), table)


def test_study_on_an_executor_equals_the_study_in_this_process(tmp_path) -> None:
    # closed loops (guess, oracle, adaptive), ceilings and Monte Carlo chunks queued on a pool of 2 (threads here; the
    # tasks pickle for worker processes) give the same experiments, ceilings and estimates as in this process
    cfg = validation_from_dict(yaml.safe_load(SMALL) | {
        "monte_carlo": {"n_realisations": 4, "seed": 1, "chunk_size": 3},
        "designs": [{"signal": "polarization"}, {"signal": "doe", "name": "doe_V", "param": "V", "q_I": 5.0e4}]})
    runs = []
    with ThreadPoolExecutor(2) as pool:
        for executor in (None, pool):
            study = _Study(cfg, tmp_path / ("serial" if executor is None else "pool"))
            experiments = study.experiments(executor)
            runs.append((experiments, *study.score(experiments, executor)))
            pickle.dumps((study.closed_loop, experiments[0]))
    (serial, serial_ceilings, serial_mc), (pooled, pooled_ceilings, pooled_mc) = runs
    assert [(e.name, e.case) for e in pooled] == [(e.name, e.case) for e in serial]
    assert [e.name for e in serial] == ["polarization", "doe_V", "polarization", "doe_V guess", "doe_V oracle",
                                        "doe_V adaptive"]
    for a, b in zip(pooled, serial, strict=True):
        np.testing.assert_array_equal(a.u, b.u)
        assert a.adaptive_history == b.adaptive_history
    design, plant = cfg.designs[1], pooled[2].plant  # each closed loop is the one its name says
    for experiment, mode in zip(pooled[3:], ("guess", "oracle", "adaptive"), strict=True):
        u = study.closed_loop(_ClosedLoop(design, plant, mode))
        np.testing.assert_array_equal(experiment.u, u[:, 0] if mode == "adaptive" else u)
    assert pooled_ceilings.keys() == serial_ceilings.keys()
    for key, ceil in serial_ceilings.items():
        assert pooled_ceilings[key].ceiling == ceil.ceiling and pooled_ceilings[key].best == ceil.best
    for a, b in zip(pooled_mc, serial_mc, strict=True):
        np.testing.assert_array_equal(a.estimates, b.estimates)


def test_cli_reports_a_bad_validation_file_in_one_line(tmp_path, capsys) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("kind: validation\nstudy: bad\ndesigns: [{signal: prbs}]\n")
    assert main(["run", str(path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "benchmark" in err
