# The two commands of the README: `make quickstart` and `make test`.
# Both create .venv and install what they need on first use.
export OMP_WAIT_POLICY := PASSIVE
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE ?= 1

.PHONY: venv quickstart test test-fast

venv:
	@bash scripts/setup-venv.sh

quickstart: venv
	.venv/bin/vla0 quickstart --out quickstart

test: venv
	.venv/bin/python -m pytest -q tests

test-fast: venv
	.venv/bin/python -m pytest -q -m "not slow" tests
