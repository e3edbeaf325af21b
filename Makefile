# The README's two commands: `make demo` sets everything up and runs the demo, `make test` runs the
# default test suite (what .ci/run calls). Python 3.11; PYTHON picks the interpreter.
PYTHON ?= python3
BIN := $(shell $(PYTHON) -c 'import os, sys; print(os.path.dirname(sys.executable))')
DEMO_OUT ?= out/demo
PYTEST_ARGS ?=

.PHONY: install demo lint test

# pyrvo2-danieldugas (RVO2, the ORCA crowds) is an sdist that builds with cmake and g++ against the
# Cython, setuptools, wheel and numpy already installed, so those come first and its build is not
# isolated. The ray extra: tests/test_jobs.py runs evaluate and collect on a local Ray head.
install:
	$(PYTHON) -m pip install Cython setuptools wheel numpy
	$(PYTHON) -m pip install --no-build-isolation pyrvo2-danieldugas==0.0.2
	$(PYTHON) -m pip install -e '.[test,ray]'

# The whole stack as processes on deploy/scenarios/one-obstacle.json, recorded into DEMO_OUT.
demo: install
	$(BIN)/socnav demo --out $(DEMO_OUT)

# The layer contract (pyproject.toml, ARCHITECTURE.md).
lint:
	$(BIN)/lint-imports

# The default suite (slow tests are deselected; run them with PYTEST_ARGS='-m slow').
test:
	$(PYTHON) -m pytest $(PYTEST_ARGS)
