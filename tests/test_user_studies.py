"""Study files of a user's own model (issue deliverable 5): registered in a Python file named by ``--models``.

The model is a linear first-order heater written here as text, saved to a temporary ``.py`` file and loaded by the
command line, as a user would; every command gets it through ``--models`` (a study file never names code).
"""

import importlib.metadata
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import pandas as pd
import pytest
from conftest import HEATER_SOURCE

import doe_mpc_cvx as dmc
from doe_mpc_cvx import workers
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.errors import ConfigError
from doe_mpc_cvx.models import registry

pytestmark = pytest.mark.usefixtures("isolated_registry")  # conftest: each test its own models file


MULTI = """
kind: multi
study: heater_multi
model: {kind: heater_t, values: {tau: 25.0}}
params: [tau, gain]
n_steps: 80
benchmark: {kind: random_steps, min_dwell_s: 10, max_dwell_s: 30}
reference: operating_point
controller: {horizon: 8, q_R: 0.0}
runs:
  - {name: D, criterion: D, q_I: 1.0}
  - {name: trace, criterion: trace, q_I: 1.0}
"""


def _write(tmp_path, study=MULTI, kind="heater_t"):
    models = tmp_path / "heater_models.py"
    models.write_text(HEATER_SOURCE.format(kind=kind))
    config = tmp_path / "study.yaml"
    config.write_text(study)
    return models, config


def test_multi_study_of_a_user_model_runs_shows_caches_and_is_invalidated_by_an_edit(tmp_path, capsys):
    models, config = _write(tmp_path)
    out = ["--out", str(tmp_path / "results"), "--quiet"]
    # two designs on two worker processes: each spawned worker must load the models file to build the model
    assert main(["run", str(config), "--models", str(models), "--jobs", "2", *out]) == 0
    assert "2 points computed, 0 from cache" in capsys.readouterr().out
    folder = tmp_path / "results" / "heater_multi"
    table = pd.read_csv(folder / "summary.csv", keep_default_na=False)
    assert list(table["run"]) == ["benchmark", "D", "trace"] and (table["error"] == "").all()
    assert not any(c.endswith("_kpa") for c in table.columns)
    assert (table.loc[1:, "logdet_gain_vs_benchmark"] > 0).all()  # pure information (q_R: 0) beats the benchmark
    assert table["outputs_within_limits"].all()
    markdown = (folder / "summary.md").read_text()
    assert "80 samples of 1 s" in markdown and "in degC" in markdown

    assert main(["show", str(config), "--models", str(models), "--out", str(tmp_path / "results")]) == 0
    shown = capsys.readouterr().out
    assert "logdet_gain_vs_benchmark" in shown and "trace" in shown

    assert main(["run", str(config), "--models", str(models), "--jobs", "1", *out]) == 0
    assert "0 points computed, 2 from cache" in capsys.readouterr().out

    models.write_text(models.read_text().replace("ambient=20.0", "ambient=21.0"))  # the code changed, not the file
    assert main(["run", str(config), "--models", str(models), "--jobs", "1", *out]) == 0
    assert "2 points computed, 0 from cache" in capsys.readouterr().out


def test_user_model_study_takes_its_limits_reference_steps_and_a_prbs(tmp_path, capsys):
    study = MULTI.replace("reference: operating_point", "reference: {steps: [[0, 40.0], [40, 45.0]]}").replace(
        "benchmark: {kind: random_steps, min_dwell_s: 10, max_dwell_s: 30}", "benchmark: {kind: prbs, bit_s: 10}"
    ) + "limits: {u_min: 10.0, u_max: 90.0, du_dt_max: 2.0, y_min: 25.0, y_max: 70.0}\n"
    models, config = _write(tmp_path, study)
    assert main(["run", str(config), "--models", str(models), "--jobs", "1", "--out", str(tmp_path), "--quiet"]) == 0
    capsys.readouterr()
    from doe_mpc_cvx.studies.multi import _setting
    from doe_mpc_cvx.studies.multi_config import load_multi_config

    setting = _setting(load_multi_config(config))
    assert setting.limits.inputs(1)[0][0] == 10.0 and setting.y_max[0] == 70.0  # the study's, not the model's
    assert setting.u_bench.min() >= 10.0 - 1e-9 and setting.u_bench.max() <= 90.0 + 1e-9
    assert setting.u_bench.max() - setting.u_bench.min() > 20.0  # a PRBS between levels, not a constant
    assert abs(setting.reference[0, 0] - 40.0) < 1e-12 and abs(setting.reference[-1, 0] - 45.0) < 1e-12


@pytest.mark.parametrize(
    "change,models_text,message",
    [
        (("kind: heater_t,", "kind: nosuch,"), None, "model.kind = 'nosuch': unknown model kind; known: cathode, "
                                                      "heater_t, quadtank"),
        (("tau: 25.0", "R0: 3.0"), None, "model.values.R0: not a parameter of model 'heater_t'; its parameters are "
                                         "tau, gain, ambient, u0"),
        (("tau: 25.0", "tau: -1.0"), None, "model.values.tau = -1.0: model 'heater_t' refuses it: ValueError"),
        (("params: [tau, gain]", "params: [tau, R]"), None, "params: 'R' is not a parameter of model 'heater_t'; "
                                                           "its parameters are tau, gain"),
        (None, "raise RuntimeError('no bench connected')\n", "line 1: raised RuntimeError: no bench connected"),
        (None, "def f(:\n", "line 1: syntax error"),
    ],
)
@pytest.mark.parametrize("command", ["validate", "run"])
def test_user_model_mistakes_are_one_line_and_exit_2(tmp_path, capsys, change, models_text, message, command):
    models, config = _write(tmp_path, MULTI.replace(*change) if change else MULTI)
    if models_text is not None:
        models.write_text(models_text)
    extra = ["--out", str(tmp_path), "--quiet"] if command == "run" else []
    assert main([command, str(config), "--models", str(models), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err and "Traceback" not in err
    assert not (tmp_path / "heater_multi").exists()


def test_missing_models_file_or_module_is_one_line(tmp_path, capsys):
    _, config = _write(tmp_path)
    for spec, message in ((str(tmp_path / "nope.py"), "no such file"), ("no_such_module_x", "cannot be imported")):
        assert main(["validate", str(config), "--models", spec]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err
    assert main(["validate", str(config)]) == 2  # without --models the kind is unknown: the file names no code
    assert "unknown model kind" in capsys.readouterr().err


def test_register_model_is_public_and_keeps_the_built_in_kinds():
    assert dmc.register_model is registry.register_model

    @dmc.register_model("tiny_gain")
    def tiny(gain=2.0):
        return dmc.CathodeModel(V=gain / 100.0)

    assert registry.build_model("tiny_gain", {"gain": 1.0}).parameter("V") == pytest.approx(0.01)
    assert registry.model_source_digest("tiny_gain") is not None  # this test file's content
    assert registry.model_source_digest("cathode") is None and registry.model_source_digest("quadtank") is None
    with pytest.raises(ConfigError, match="built-in model kind"):
        dmc.register_model("cathode")(tiny)
    with pytest.raises(ConfigError, match=r"unknown model kind; known: cathode, quadtank, tiny_gain"):
        registry.model_factory("tiny_gainz")
    with pytest.raises(ConfigError, match=r"^model.values.gain = -1.0: model 'tiny_gain' refuses it"):
        registry.build_model("tiny_gain", {"gain": -1.0})


def test_installed_package_registers_through_its_entry_point_on_first_lookup(tmp_path, monkeypatch):
    package = tmp_path / "heater_pkg.py"
    factory = "\n\ndef factory(**values):\n    return heater(**values)\n"
    package.write_text(HEATER_SOURCE.format(kind="unused") + factory)
    monkeypatch.syspath_prepend(str(tmp_path))
    entry = importlib.metadata.EntryPoint("ep_heater", "heater_pkg:factory", registry.ENTRY_POINT_GROUP)
    asked = []

    def entry_points(group):
        asked.append(group)
        return [entry]

    monkeypatch.setattr(registry.importlib.metadata, "entry_points", entry_points)
    monkeypatch.setattr(registry, "_ENTRY_POINTS_LOADED", False)
    assert registry.build_model("cathode", {}) is not None and asked == []  # a known kind loads no package
    model = registry.build_model("ep_heater", {"tau": 10.0})
    assert asked == [registry.ENTRY_POINT_GROUP] and model.parameter("tau") == 10.0


def test_a_worker_not_started_by_the_package_loads_the_models_before_its_task(tmp_path):
    """What a Dask task does (:func:`~doe_mpc_cvx.workers.run_prepared`): a plain spawned process, without the
    package's initializer, knows the kind only through the setups carried with the task."""
    models, _ = _write(tmp_path, kind="heater_w")
    registry.load_models(str(models))
    setup = workers.worker_setup()
    assert any(fn is registry.load_source for fn, _ in setup)
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        names = pool.submit(workers.run_prepared, setup, registry.factory_parameters, "heater_w").result()
        with pytest.raises(ConfigError, match="unknown model kind"):
            pool.submit(registry.factory_parameters, "heater_never").result()
    assert names == ("tau", "gain", "ambient", "u0")
