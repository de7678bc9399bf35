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

test: setup
	$(WITH_ROS) $(VENV_PY) -m pytest tests -q

# Model, contract, runner and unit tests: no DDS, no ROS processes, in parallel on
# every core (pytest-xdist; ~25 s on 2 cores). `make test` stays serial (DDS timing).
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
