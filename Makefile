# DeepForge ROS: every command first runs the idempotent setup (seconds when nothing changed).
SHELL := /bin/bash
ENV := source ./env.sh

.PHONY: setup demo test test-slow lint doctor closed-loop clean

setup:
	@bash scripts/setup.sh

## The main job: the closed loop as a ROS 2 graph (plant, soft sensor, MPC, recorder as separate
## processes) on the paper's disturbance case, recorded to bags/<run-id>/.
demo: setup
	@$(ENV) && deepforge run

## Lint, type-check and run the test suite (what CI runs).
test: setup lint
	@$(ENV) && python -m pytest -m "not slow"

## The long tests too (soak, large suites).
test-slow: setup
	@$(ENV) && python -m pytest

lint: setup
	@$(ENV) && ruff check . && mypy

doctor: setup
	@$(ENV) && deepforge doctor

## The paper's disturbance case in closed loop on the FE plant (library level, ~20 s).
closed-loop: setup
	@$(ENV) && deepforge closed-loop --suite paper --controllers open-loop mpc \
	  --plot closed_loop_paper.png

clean:
	rm -rf build install log env.sh
