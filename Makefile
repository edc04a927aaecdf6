# `make quickstart`: set up .venv if needed, then collect MT10 demos, train, evaluate and report.
# `make test`: set up .venv if needed, then run the whole test suite.
.PHONY: setup test quickstart

setup:
	bash scripts/setup.sh

test: setup
	.venv/bin/python -m pytest

quickstart: setup
	MUJOCO_GL=$${MUJOCO_GL:-egl} .venv/bin/skilldiffuser-quickstart --overwrite=true
