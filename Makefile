# The commands of the README: `make quickstart`, `make test` (the whole suite, what CI runs)
# and `make test-fast` (without the tests marked slow). Each creates .venv and installs what
# it needs on first use; scripts/setup-venv.sh lets one install run at a time. The tests run in
# TEST_WORKERS processes (pytest-xdist; 2 by default, one per core of the 2-core CI machine, as
# each test uses one torch thread); `make test TEST_WORKERS=0` runs them in one process.
export OMP_WAIT_POLICY := PASSIVE
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE ?= 1
TEST_WORKERS ?= 2
PYTEST := .venv/bin/python -m pytest -q -n $(TEST_WORKERS) --dist worksteal

.PHONY: venv quickstart test test-fast

venv:
	@bash scripts/setup-venv.sh

quickstart: venv
	.venv/bin/vla0 quickstart --out quickstart

test: venv
	$(PYTEST) --durations=20 tests

test-fast: venv
	$(PYTEST) -m "not slow" tests
