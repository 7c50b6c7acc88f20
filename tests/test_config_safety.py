"""Study files as untrusted input: what the loader refuses, the schema's bounds, and the refusals' wording.

Every refusal goes through the command line (``validate`` and, where it matters, ``run``) and must be one line
``error: <file>: <key path> = <value>: <what is allowed>`` with exit status 2.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

import doe_mpc_cvx as dmc
from doe_mpc_cvx.cli import main
from doe_mpc_cvx.maths.signals import MAX_SAMPLES, polarization_curve, polarization_length, staircase
from doe_mpc_cvx.studies.config import load_study
from doe_mpc_cvx.studies.studyfile import MAX_DEPTH, MAX_NODES, MAX_STUDY_BYTES

#: The classic "billion laughs": nine levels of nine aliases, 9^9 = 387 million strings once expanded.
ALIAS_BOMB = "a: &a [lol,lol,lol,lol,lol,lol,lol,lol,lol]\n" + "".join(
    f"{n}: &{n} [{','.join([f'*{p}'] * 9)}]\n" for p, n in zip("abcdefgh", "bcdefghi", strict=True))


def _validate_error(config: Path, capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``doe-mpc validate`` on one file; assert exit 2 and a single ``error:`` line; return that line."""
    assert main(["validate", str(config)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1, captured.err
    assert captured.err.startswith(f"error: {config}: ") and "Traceback" not in captured.err
    return captured.err


def _write(tmp_path: Path, text: str, name: str = "study.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_alias_bomb_is_refused_at_its_first_anchor_without_expanding(tmp_path, capsys):
    assert len(ALIAS_BOMB) <= 448
    assert len(yaml.compose(ALIAS_BOMB).value) == 9  # it is valid YAML: the refusal is the loader's choice
    err = _validate_error(_write(tmp_path, ALIAS_BOMB), capsys)
    assert "line 1, column 4: anchor &a refused: YAML anchors and aliases are not supported" in err


def test_a_single_alias_is_refused_too(tmp_path, capsys):
    err = _validate_error(_write(tmp_path, "study: &name x\nmodel: {u0: 50}\n"), capsys)
    assert "anchor &name refused" in err


@pytest.mark.parametrize("opening", ["[", "{a: ", "- "])
def test_deep_nesting_is_one_line_not_a_recursion_error(tmp_path, capsys, opening):
    """100,000 ``[`` (the issue's 3,000-line RecursionError); 60,000 ``{a: `` (within the size cap)."""
    if opening == "- ":  # block style: one level per line
        text = "".join("  " * i + "-\n" for i in range(200))
    else:
        text = opening * (100_000 if opening == "[" else 60_000)
    err = _validate_error(_write(tmp_path, text), capsys)
    assert f"nested deeper than {MAX_DEPTH} levels" in err


def test_too_many_values_are_refused_before_they_are_all_parsed(tmp_path, capsys):
    steps = ", ".join(f"[{t}.0, 110000]" for t in range(MAX_NODES))
    err = _validate_error(_write(tmp_path, f"study: x\nreference: {{steps: [{steps}]}}\n"), capsys)
    assert f"more than {MAX_NODES:,} values" in err and "CSV" in err


@pytest.mark.parametrize(
    "text,where",
    [
        ("study: x\nstudy: y\n", "line 2, column 1: study: duplicate key"),
        ("study: x\nmodel: {c: 1.0e-7, V: 0.01, c: 2.0e-7}\n", "model.c: duplicate key"),
        ("study: x\nruns:\n  - controller: {q_I: 1, q_I: 2}\n", "runs[0].controller.q_I: duplicate key"),
        ("study: x\n1: 2\n", "(top level): key '1' is not a name; keys must be text"),
    ],
)
def test_duplicate_and_non_text_keys_are_refused_with_their_key_path(tmp_path, capsys, text, where):
    assert where in _validate_error(_write(tmp_path, text), capsys)


def test_non_regular_files_are_refused_before_reading(tmp_path, capsys):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    zero = tmp_path / "zero.yaml"
    zero.symlink_to("/dev/zero")
    folder = tmp_path / "folder.yaml"
    folder.mkdir()
    assert "is a FIFO, not a regular file" in _validate_error(fifo, capsys)
    assert "is a device, not a regular file" in _validate_error(zero, capsys)
    assert "is a directory, not a regular file" in _validate_error(folder, capsys)


def test_oversized_and_non_utf8_files_are_refused(tmp_path, capsys):
    big = _write(tmp_path, "study: x\n" + "#" * MAX_STUDY_BYTES + "\n", "big.yaml")
    assert f"larger than {MAX_STUDY_BYTES:,} bytes" in _validate_error(big, capsys)
    latin = tmp_path / "latin.yaml"
    latin.write_bytes("study: x\ndescription: caf\xe9\n".encode("latin-1"))
    assert "not UTF-8 text (byte 25)" in _validate_error(latin, capsys)


def test_python_tags_and_unreadable_values_are_one_line(tmp_path, capsys):
    tag = _write(tmp_path, "study: !!python/object/apply:os.system [echo hi]\n", "tag.yaml")
    assert "could not determine a constructor" in _validate_error(tag, capsys)
    digits = _write(tmp_path, f"study: x\nn_steps: {'9' * 5000}\n", "digits.yaml")
    assert "an integer of more than 4300 digits" in _validate_error(digits, capsys)


def test_exponent_numbers_without_dot_or_sign_are_numbers_and_quoted_ones_text(tmp_path, capsys):
    study = load_study(_write(tmp_path, "study: x\ncontroller: {q_I: 1e5, slack_penalty: 2.5e4}\n"))
    assert study.base.controller.q_I == 1e5 and study.base.controller.slack_penalty == 2.5e4
    assert yaml.safe_load("a: 1e5") == {"a": "1e5"}  # the project's loader did not change PyYAML's own
    err = _validate_error(_write(tmp_path, "study: x\ncontroller: {q_I: '2.5e4'}\n", "quoted.yaml"), capsys)
    assert "controller.q_I = '2.5e4': must be a finite number in [0, 1e+09] per kPa^2, not text: write the " \
           "number without quotes" in err


@pytest.mark.parametrize(
    "section,message",
    [
        # the tracebacks, hangs and accepted nonsense: each now names its key and its range
        ("benchmark: {dwell_s: 1.0e+12}", "benchmark.dwell_s = 1000000000000.0: must be a finite number in [0, 1"),
        ("benchmark: {dwell_s: .inf}", "benchmark.dwell_s = inf: must be a finite number"),
        ("benchmark: {high: 1e308}", "benchmark.high = 1e+308: must be a finite number in (0, 10000] A"),
        ("benchmark: {step: 1e-300}", "benchmark.step = 1e-300: must be a finite number in [0.001, 10000] A"),
        ("benchmark: {rate_per_s: 1e-300}", "benchmark.rate_per_s = 1e-300: must be a finite number in [0.001, 1e+06]"),
        ("n_steps: 1e11", "n_steps = 100000000000.0: must be an integer in [1, 1000000] samples, not float"),
        ("controller: {sigma: 1e-308}", "controller.sigma = 1e-308: must be a finite number in [1, 1e+06] Pa"),
        ("controller: {horizon: 2000}", "controller.horizon = 2000: building the controller would take about 14.4 GB"),
        ("controller: {horizon: true}", "controller.horizon = True: must be an integer in [1, 2000] samples, not true"),
        ("controller: {q_I: 1e308}", "controller.q_I = 1e+308: must be a finite number in [0, 1e+09] per kPa^2"),
        ("controller: {r: 1e308}", "controller.r = 1e+308: r must be auto, a finite number in [0, 1e12]"),
        ("controller: {r: .inf}", "controller.r = inf: r must be auto, a finite number in [0, 1e12]"),
        ("controller: {r: {r_min_factor: .nan}}", "r must be auto, a finite number"),
        ("disturbance: {amplitude: .nan}", "disturbance.amplitude = nan: must be a finite number in [-10000, 10000] A"),
        ("disturbance: {amplitude: 400}", "amplitude = 400.0: must be at most the input range limits.u_max"),
        ("disturbance: {t: .inf}", "disturbance.t = inf: must be a finite number in [0, 1e+06] s"),
        ("disturbance: {t: 156.0}", "disturbance.t = 156.0: must lie inside the experiment, [0, 156) s (1560 samples"),
        ("model: {p_atm: 1e308}", "model.p_atm = 1e+308: must be a finite number in [30000, 200000] Pa"),
        ("model: {V: 1e308}", "model.V = 1e+308: must be a finite number in [1e-06, 100] m^3"),
        ("model: {n_cells: 96.0}", "model.n_cells = 96.0: must be an integer in [1, 10000] cells, not float"),
        ("model: {u0: 360}", "model.u0 = 360.0: the operating point must lie within the input limits [0, 350] A"),
        ("model: {u0: 300}\nbenchmark: {high: 250}", "model.u0 = 300.0: the operating point must lie below the "
                                                     "benchmark's top level benchmark.high = 250 A"),
        ("limits: {du_dt_max: 1e-300}", "limits.du_dt_max = 1e-300: must be a finite number in [0.001, 1e+06] A/s"),
        ("reference: {steps: [[200.0, 110000]]}", "reference.steps = 200.0: the first step time must lie inside"),
        ("outputs: {timeseries: 1}", "outputs.timeseries = 1: Input should be a valid boolean"),
        ("n_steps: -1", "n_steps = -1: must be an integer in [1, 1000000] samples"),
        ("description: 5", "description = 5: Input should be a valid string"),
    ],
)
def test_every_number_is_finite_strict_and_in_its_physical_range(tmp_path, capsys, section, message):
    err = _validate_error(_write(tmp_path, f"study: x\n{section}\n"), capsys)
    assert message in err


def test_an_overlong_benchmark_names_its_length_and_the_cap(tmp_path, capsys):
    err = _validate_error(_write(tmp_path, "study: x\nbenchmark: {step: 0.001, dwell_s: 100}\n"), capsys)
    n = polarization_length(50.0, 350.0, 0.001, 100.0, 10.0, 0.1)
    assert f"benchmark: the polarization curve from u0 = 50 A would have {n:.4g} samples of 0.1 s, more than " \
           f"{MAX_SAMPLES:,} (27.8 h); shorten dwell_s or raise step or rate_per_s" in err


@pytest.mark.parametrize("name", ["..", ".", "...", "a/b", "../up", "", "x" * 101])
def test_the_study_name_is_a_plain_folder_name(tmp_path, capsys, name):
    err = _validate_error(_write(tmp_path, f"study: '{name}'\n"), capsys)
    assert f"{tmp_path / 'study.yaml'}: study" in err


def test_a_million_point_sweep_is_refused_before_it_is_expanded(tmp_path, capsys):
    values = ", ".join(str(float(i)) for i in range(1000))
    text = f"study: x\nsweep:\n  controller.q_I: [{values}]\n  controller.q_R: [{values}]\n"
    err = _validate_error(_write(tmp_path, text), capsys)
    assert "sweep: 1 x 1000 x 1000 (runs x sweep values) = 1,000,000 points; a study runs at most 10,000" in err


def test_validate_prints_one_line_per_distinct_reason_not_per_point(tmp_path, capsys):
    text = ("study: x\nn_steps: 30\ncontroller: {horizon: 5, q_I: 1.0e+4, r: 1.0, convexify: fold}\n"
            "sweep: {disturbance: [null, {t: 1.0, amplitude: -5}, {t: 2.0, amplitude: -5}]}\n")
    err = _validate_error(_write(tmp_path, text), capsys)
    assert ": 3 points (V_qI10000_none_" in err and "r must exceed r_min" in err


def test_a_csv_reference_error_never_quotes_the_file(tmp_path, capsys):
    (tmp_path / "secret.csv").write_text("SECRET_TOKEN=abc123\n1,2\n")
    (tmp_path / "binary.csv").write_bytes(bytes(range(256)))
    (tmp_path / "zero.csv").symlink_to("/dev/zero")
    for name, reason in [("secret.csv", "does not have exactly the columns t_s,y_Pa"),
                         ("binary.csv", "is not UTF-8 text"), ("zero.csv", "is a device, not a regular file")]:
        err = _validate_error(_write(tmp_path, f"study: x\nreference: {{path: {name}}}\n"), capsys)
        assert reason in err and "SECRET" not in err and "abc123" not in err


def test_u0_within_one_step_of_high_gives_the_benchmark_up_to_high_and_back(tmp_path, capsys):
    """The API and the study file (both raised IndexError): levels 350 A, then back to u0 = 345 A."""
    u = polarization_curve(dmc.CathodeModel(u0=345.0))
    up, down = np.linspace(345.0, 350.0, 6)[1:], np.linspace(350.0, 345.0, 6)[1:]  # 5 A at 1 A per sample
    expected = np.concatenate([up, np.full(80, 350.0), down, np.full(80, 345.0)])
    np.testing.assert_allclose(u, expected, rtol=0, atol=1e-12)
    assert main(["validate", str(_write(tmp_path, "study: x\nmodel: {u0: 345}\nn_steps: 40\n"))]) == 0
    capsys.readouterr()
    with pytest.raises(dmc.SignalError, match="high > u0"):
        polarization_curve(dmc.CathodeModel(u0=350.0))


@pytest.mark.parametrize("kw", [{"step": 1e-300}, {"high": 1e308}, {"dwell_s": 1e12}, {"rate_per_s": 1e-300},
                                {"dwell_s": float("inf")}])
def test_the_api_refuses_a_benchmark_too_long_to_build(kw):
    with pytest.raises(dmc.SignalError):
        polarization_curve(**kw)


@pytest.mark.parametrize("seed", range(6))
def test_the_benchmark_length_is_known_before_it_is_built(seed):
    rng = np.random.default_rng(seed)
    u0, high = rng.uniform(0, 200), rng.uniform(210, 400)
    step, dwell, rate = rng.uniform(3, 120), rng.uniform(0, 12), rng.uniform(0.5, 40)
    model = dmc.CathodeModel(u0=u0)
    curve = polarization_curve(model, high, step, dwell, rate)
    assert polarization_length(u0, high, step, dwell, rate, 0.1) == curve.size
    assert staircase(u0, [high], 0.0, rate, 0.1).size == int(np.ceil((high - u0) / (rate * 0.1) - 1e-9))


def test_the_shipped_studies_validate_with_their_committed_run_ids():
    """The bounds accept every shipped study and change no digest (cache keys and run ids are as committed)."""
    for name in ("paper", "sweep_c", "sweep_V"):
        committed = pd.read_csv(f"results/{name}/summary.csv")["run_id"].tolist()
        assert [run.run_id() for run in load_study(f"experiments/{name}.yaml").runs] == committed


@pytest.mark.parametrize(
    "change,message",
    [
        (("sigma: 100.0", "sigma: .nan"), "sigma = nan: must be a finite number in [0.001, 1e+06] Pa"),
        (("low: 100.0, high: 300.0", "low: 100.0, high: 400.0"), "designs.3 = 'low 100, high 400': the levels"),
        (("n_realisations: 200", "n_realisations: true"), "monte_carlo.n_realisations = True: must be an integer"),
        (("update_every_s: 10.0", "update_every_s: 1e-300"), "mismatch.update_every_s = 1e-300: must be a finite"),
        (("model: {}", "model: {u0: 400}"), "model.u0 = 400.0: the operating point must lie within the input"),
        (("study: validation", "study: '..'"), "study = '..': must be a plain folder name"),
    ],
)
def test_validation_studies_have_the_same_bounds(tmp_path, capsys, change, message):
    text = Path("experiments/validation.yaml").read_text()
    assert change[0] in text
    assert message in _validate_error(_write(tmp_path, text.replace(*change)), capsys)


@pytest.mark.parametrize(
    "source,change,message",
    [
        ("quadtank", ("horizon: 20", "horizon: 300"), "controller.horizon = 300: building the controller would take "
                                                      "about 1.3 GB (about 3.6 kB x (horizon x 2 inputs)^2)"),
        ("quadtank", ("dt: 1.0", "dt: .inf"), "dt = inf: must be a finite number in [1e-06, 1e+06]"),
        ("cathode_joint", ("model: {kind: cathode}", "model: {kind: cathode, values: {n_cells: 96.5}}"),
         "model.values.n_cells = 96.5: must be an integer in [1, 10000] cells"),
        ("cathode_joint", ("q_I: 0.06}", "q_I: '0.06'}"), "runs.0.q_I = '0.06': must be a finite number"),
        ("cathode_joint", ("dt: 0.1", "dt: 0.1\nn_steps: 2000000"), "n_steps = 2000000: must be an integer in [1, "),
    ],
)
def test_multi_studies_have_the_same_bounds(tmp_path, capsys, source, change, message):
    text = Path(f"experiments/{source}.yaml").read_text()
    assert change[0] in text
    assert message in _validate_error(_write(tmp_path, text.replace(change[0], change[1], 1)), capsys)


def test_validate_builds_the_signals_and_controllers_of_validation_and_multi_studies(tmp_path, capsys):
    """What ``run`` would refuse (an excitation at the Nyquist frequency, r below r_min) ``validate`` refuses."""
    text = Path("experiments/validation.yaml").read_text().replace("f_max_hz: 0.1", "f_max_hz: 5.0")
    assert main(["validate", str(_write(tmp_path, text, "v.yaml"))]) == 2
    assert capsys.readouterr().err == (f"error: {tmp_path / 'v.yaml'}: design multisine: multisine needs 0 < f_min_hz "
                                       "<= f_max_hz < 5.0 Hz and n_tones >= 1\n")
    text = Path("experiments/cathode_joint.yaml").read_text().replace("E, q_I: 5.0e+6, r: spectral", "E, q_I: 5.0e+6, "
                                                                      "r: 1.0e-9")
    assert main(["validate", str(_write(tmp_path, text, "m.yaml"))]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {tmp_path / 'm.yaml'}: design E: input-increment penalty "
                                                   "r = 1e-09 makes the QP Hessian indefinite")


@pytest.mark.parametrize(("text", "value"), [("1:40", "1:40"), ("1_00", "1_00"), ("017", 17), ("0o17", 15),
                                             ("1e5", 1e5), ("2.5e4", 2.5e4), ("0b11", "0b11"), ("-.inf", -np.inf)])
def test_study_files_read_numbers_as_yaml_1_2_does(text, value):
    from doe_mpc_cvx.studies.studyfile import StudyLoader

    assert yaml.load(f"a: {text}", StudyLoader)["a"] == value
