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

# Two passes: the in-process tests on every core (xdist), then the ones that start real
# processes or follow the wall clock one at a time: a lock-step run uses both cores while it
# runs, and a real-time run beside anything CPU-bound is starved (docs/architecture.md, Tests).
# Both passes run; either failing fails the target.
TESTS_PARALLEL := -m "not network and not realtime" -n auto --maxprocesses 4
TESTS_SERIAL := -m "network or realtime"

test: $(STAMP) bytecode
	@echo "Running the test suite (9-10 minutes on 2 quiet cores): 743 in-process tests (~1.5 min), then 78 that start real processes (7-9 min)."
	@rc=0; \
	$(BIN)/python -m pytest -q -p no:cacheprovider $(TESTS_PARALLEL) || rc=1; \
	$(BIN)/python -m pytest -q -p no:cacheprovider --durations=12 $(TESTS_SERIAL) || rc=1; \
	exit $$rc

bench: $(STAMP) bytecode
	$(BIN)/dat-mesh bench

lint: $(STAMP)
	$(BIN)/ruff check dat_mesh agents injector tests
	$(BIN)/mypy dat_mesh agents injector

clean:
	rm -rf $(VENV) runs build *.egg-info
