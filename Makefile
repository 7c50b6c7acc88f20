# doe_mpc_cvx: every target creates .venv from pyproject.toml first; nothing relies on what is installed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# The QPs and models here are small: multithreaded BLAS only adds overhead (the D-optimal cathode design runs
# more than twice as slow with the default threads).
export OPENBLAS_NUM_THREADS ?= 1
export OMP_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1
# Python's bytecode cache on: the suite and the workers start many interpreters, and with PYTHONDONTWRITEBYTECODE
# set each would compile the package from source again.
export PYTHONDONTWRITEBYTECODE :=

.PHONY: experiments reference test stress lint bench bench-pipeline bench-controller bench-libraries bench-against clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

experiments: $(STAMP)
	$(PY) -m doe_mpc_cvx run experiments/*.yaml
	@echo "tables and figures are in results/<study>/; print one with: $(PY) -m doe_mpc_cvx show <study>"

# The offline optimum, the reference front of the Pareto study (several minutes; results/pareto_offline/ is committed).
reference: $(STAMP)
	$(PY) -m doe_mpc_cvx run experiments/reference/*.yaml

# Two workers (pytest-xdist), one per core. --dist loadgroup: tests go to whichever worker is free, except those of
# a file marked xdist_group (its expensive module fixtures are then built once, on one worker).
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup

stress: $(STAMP)
	$(PY) -m pytest -q -m stress
	@echo "figures in results/stress/summary.csv"

bench: $(STAMP)
	$(PY) -m pip install --quiet -e '.[bench]'
	$(PY) benchmarks/bench.py
	$(PY) benchmarks/pipeline.py
	$(PY) benchmarks/libraries.py

# Wall times of the main job alone (start-up, validate, a cold run of experiments/*.yaml and its rerun from cache).
bench-pipeline: $(STAMP)
	$(PY) benchmarks/pipeline.py

# A cold run of every study in one process, timed inside DAQP, the FFTs, expm and LAPACK (results/bench/libraries.csv).
bench-libraries: $(STAMP)
	$(PY) benchmarks/libraries.py

# The controller rows of the benchmark only (results/bench/controller.csv), without the slow cvxpy and IPOPT rows.
bench-controller: $(STAMP)
	$(PY) -m pip install --quiet -e '.[bench]'
	$(PY) benchmarks/bench.py --controller

# A cold run of the base's study files (in one process and with workers) and the suite, alternating with an earlier
# commit: make bench-against BASE=<commit> (results/bench/against.csv).
bench-against: $(STAMP)
	$(PY) benchmarks/against.py --base $(BASE)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
