# preterm-lung-sim developer entry points.  `make demo` / `make test` run the
# (idempotent, fast-when-done) setup first.
SHELL := /bin/bash
VENV_PY := .venv/bin/python
WITH_ROS := scripts/with_ros_env

.PHONY: setup demo test test-fast lint typecheck imports gate reproduce bench

setup:
	scripts/setup.sh

demo: setup
	$(WITH_ROS) $(VENV_PY) -m preterm_lung_sim.tools.demo

# The whole suite in two passes, both on the two cores (pytest-xdist): everything
# without ROS a module per worker (module fixtures stay whole), then the ROS tests: the
# DDS modules one at a time on one worker (tests/conftest.py: group "dds"), the modules
# that only start the CLI in the ROS environment beside them. Both passes always run;
# either failing fails the target.
test: setup
	@rc=0; \
	$(WITH_ROS) $(VENV_PY) -m pytest tests -q -m "not ros" -n 2 --dist loadfile || rc=1; \
	$(WITH_ROS) $(VENV_PY) -m pytest tests -q -m ros -n 2 --dist loadgroup || rc=1; \
	exit $$rc

# Model, contract, runner and unit tests: no DDS, no ROS processes, in parallel on
# every core (pytest-xdist). `make test` runs these and the rest (DDS tests serially).
test-fast: setup
	$(WITH_ROS) $(VENV_PY) -m pytest tests -q -m "not ros and not slow" -n auto

lint:
	@if [ -x .venv/bin/ruff ]; then .venv/bin/ruff check .; else ruff check .; fi

typecheck: setup
	$(WITH_ROS) .venv/bin/mypy

# The floors (.importlinter): no import runs back up a floor.
imports: setup
	$(WITH_ROS) .venv/bin/lint-imports

# The developer gate .ci/run runs before the suite: ruff, mypy clean on src/, the floors.
gate: setup lint typecheck imports

reproduce: setup
	$(WITH_ROS) .venv/bin/preterm-lung reproduce --out docs/reproduction.md

bench:
	$(WITH_ROS) $(VENV_PY) bench/model_speed.py
	$(WITH_ROS) $(VENV_PY) bench/node_speed.py
