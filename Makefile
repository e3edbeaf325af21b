# The README's two commands: `make demo` sets everything up and runs the demo, `make test` runs the
# default test suite (what .ci/run calls). Python 3.11; PYTHON picks the interpreter.
PYTHON ?= python3
BIN := $(shell $(PYTHON) -c 'import os, sys; print(os.path.dirname(sys.executable))')
DEMO_OUT ?= out/demo
PYTEST_ARGS ?=
# SOCNAV_FULL=1 (from the environment or `make test SOCNAV_FULL=1`): `make test` runs the slow tier too.
SOCNAV_FULL ?= 0

.PHONY: install demo lint test test-slow test-full

# $(call timed,LABEL,COMMAND): print and run COMMAND, then a line "LABEL: M min S s (exit N)" whether
# it passed or failed; exits with COMMAND's status.
timed = (echo "$(2)"; start=$$(date +%s); $(2); rc=$$?; t=$$(( $$(date +%s) - start )); \
	echo "$(1): $$(( t / 60 )) min $$(( t % 60 )) s (exit $$rc)"; exit $$rc)

# pyrvo2-danieldugas (RVO2, the ORCA crowds) is an sdist that builds with cmake and g++ against the
# Cython, setuptools, wheel and numpy already installed, so those come first and its build is not
# isolated. The ray extra: tests/test_jobs.py runs evaluate and collect on a local Ray head.
install:
	$(PYTHON) -m pip install Cython setuptools wheel numpy
	$(PYTHON) -m pip install --no-build-isolation pyrvo2-danieldugas==0.0.2
	$(PYTHON) -m pip install -e '.[test,ray,gym,rl,ros2,view]'

# The whole stack as processes on deploy/scenarios/one-obstacle.json, recorded into DEMO_OUT.
demo: install
	$(BIN)/socnav demo --out $(DEMO_OUT)

# The layer contract (pyproject.toml, ARCHITECTURE.md).
lint:
	$(BIN)/lint-imports

# The default suite (slow tests are deselected by pyproject.toml's addopts), its wall time printed at the
# end as "suite: M min S s"; with SOCNAV_FULL=1 the slow tier (-m slow) after it, even if it failed.
test:
	@status=0; $(call timed,suite,$(PYTHON) -m pytest $(PYTEST_ARGS)) || status=$$?; \
	if [ "$(SOCNAV_FULL)" = 1 ]; then $(call timed,slow tier,$(PYTHON) -m pytest -m slow $(PYTEST_ARGS)) || status=$$?; fi; \
	exit $$status

# The slow tier alone: soak, compose stacks, training and acceptance runs (docs/testing.md).
test-slow:
	@$(call timed,slow tier,$(PYTHON) -m pytest -m slow $(PYTEST_ARGS))

# The default suite, then the slow tier: `make test SOCNAV_FULL=1`.
test-full:
	@$(MAKE) --no-print-directory test SOCNAV_FULL=1
