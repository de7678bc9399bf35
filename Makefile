# preterm-lung-sim developer entry points.  `make demo` / `make test` run the
# (idempotent, fast-when-done) setup first.
SHELL := /bin/bash
VENV_PY := .venv/bin/python
WITH_ROS := scripts/with_ros_env

.PHONY: setup demo test lint reproduce bench

setup:
	scripts/setup.sh

demo: setup
	$(WITH_ROS) $(VENV_PY) -m preterm_lung_sim.tools.demo

test: setup
	$(WITH_ROS) $(VENV_PY) -m pytest tests -q

lint:
	@if [ -x .venv/bin/ruff ]; then .venv/bin/ruff check .; else ruff check .; fi

reproduce: setup
	$(WITH_ROS) .venv/bin/preterm-lung reproduce --out docs/reproduction.md

bench:
	$(WITH_ROS) $(VENV_PY) bench/model_speed.py
	$(WITH_ROS) $(VENV_PY) bench/node_speed.py
