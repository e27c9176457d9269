# The README's two commands: `make demo` and `make test`. Both set up .venv when needed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: demo test test-all bench setup clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

# Non-editable installs go stale when sources change, so the project is installed editable.
$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install -q -e '.[photos]'
	$(PY) -c "import d3dmm._open3d as o; o.open3d()"
	# The default fitter of `d3dmm fit` (under a minute, cached), so the first fit is quick.
	$(PY) -c "import d3dmm; d3dmm.Fitter.default()"
	touch $@

$(TEST_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[test]'
	touch $@

BENCH_STAMP := $(VENV)/.installed-bench

$(BENCH_STAMP): $(TEST_STAMP)
	$(PY) -m pip install -q -e '.[test,evaluation]'
	touch $@

setup: $(STAMP)

D3DMM := $(VENV)/bin/d3dmm

# The main job on the built-in synthetic data: cross-validation (data, registration
# targets, a fitter per fold, every method scored), then a fitter on all of it and fits
# of unseen faces. Every step resumes or is quick when rerun.
demo: $(STAMP)
	$(D3DMM) crossval --config configs/quick.toml --out demo_out
	$(D3DMM) train --config configs/quick.toml --data demo_out/data --targets demo_out/targets --out demo_out/fitter.npz
	$(D3DMM) synth --config configs/quick.toml --out demo_out/test --identities 3 --samples-per-identity 1 --seed 1
	$(D3DMM) fit demo_out/test/samples/*.npz --fitter demo_out/fitter.npz --out demo_out/fits

# Two workers, one thread each: the machine's two cores (the cases are independent, each with its
# own cache; a file's cases stay on one worker, so its fixtures are built once).
test: $(TEST_STAMP)
	$(PY) -m pytest -n 2 --dist loadfile

# Every case, the slow ones too (`make test` leaves out those marked slow).
test-all: $(TEST_STAMP)
	$(PY) -m pytest -n 2 --dist loadfile -m ""

# The benchmarks' quick modes; the evaluation extra brings eos-py, timed beside our fitter.
bench: $(BENCH_STAMP)
	$(PY) benchmarks/bench_synth.py --quick
	$(PY) benchmarks/bench_registration.py --quick
	$(PY) benchmarks/bench_fit.py --quick

clean:
	rm -rf demo_out
