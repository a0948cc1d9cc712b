# The commands of the README: `make quickstart`, `make test` (the whole suite, what CI runs)
# and `make test-fast` (without the tests marked slow). Each creates .venv and installs what
# it needs on first use; scripts/setup-venv.sh lets one install run at a time.
export OMP_WAIT_POLICY := PASSIVE
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE ?= 1

.PHONY: venv quickstart test test-fast

venv:
	@bash scripts/setup-venv.sh

quickstart: venv
	.venv/bin/vla0 quickstart --out quickstart

test: venv
	.venv/bin/python -m pytest -q --durations=20 tests

test-fast: venv
	.venv/bin/python -m pytest -q -m "not slow" tests
