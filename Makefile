# Two targets a newcomer needs: `make demo` (set up, run the flagship drill: Fig. 4 as
# networked processes) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
DEMO ?= scenarios/fig4_ad_dat.toml

.PHONY: setup bytecode demo test bench lint clean

$(STAMP): pyproject.toml
	@echo "Setting up $(VENV): installing dat-mesh and its dependencies (zenoh, numpy, scipy,"
	@echo "numba, cvxpy, matplotlib, ...); this takes a couple of minutes the first time."
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --progress-bar on -e '.[dev]'
	touch $(STAMP)
	@echo "$(VENV) is ready."

setup: $(STAMP)

# Our own modules byte-compiled: a run starts eight Python processes, and where
# PYTHONDONTWRITEBYTECODE is set (as in many CI images) each would compile them from source
# (measured: 0.07-0.1 s of CPU per process). Stale files are rewritten, current ones kept.
bytecode: $(STAMP)
	@$(BIN)/python -m compileall -q dat_mesh agents injector

demo: $(STAMP) bytecode
	$(BIN)/dat-mesh run $(DEMO) --out runs/demo

# Two passes side by side (tests/suite.py): the tests that start real processes or follow the
# wall clock one at a time at normal priority (a lock-step run uses both cores while its rounds
# run, and a real-time run beside a lock-step one misses its ticks), and beside them the
# in-process tests on two workers at nice 10, on what the runs leave of the cores. Both
# passes run; either failing fails the target.
test: $(STAMP) bytecode
	@echo "Running the test suite (8-9 minutes on 2 quiet cores): 79 tests that start real processes, one at a time, beside 744 in-process tests at nice 10."
	$(BIN)/python -m tests.suite

bench: $(STAMP) bytecode
	$(BIN)/dat-mesh bench

lint: $(STAMP)
	$(BIN)/ruff check dat_mesh agents injector tests
	$(BIN)/mypy dat_mesh agents injector

clean:
	rm -rf $(VENV) runs build *.egg-info
