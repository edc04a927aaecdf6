# `make test`: set up .venv if needed, then run the whole test suite.
.PHONY: setup test

setup:
	bash scripts/setup.sh

test: setup
	.venv/bin/python -m pytest
