# Two commands for a new user: `make demo` and `make test`. Both create .venv on first use.
# For maintainers: `make test-fast` (the unit tests: no node started, two workers) and `make lint`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Ray (optional extra: experiments on a cluster); installed for the tests only, not for the demo.
RAY_STAMP := $(VENV)/.installed-ray
PKGS := $(wildcard ros2_ws/src/*/setup.py)
export AMENT_PREFIX_PATH := $(abspath $(VENV))
export PYTHONUNBUFFERED := 1

.PHONY: demo test test-fast lint venv clean

venv: $(STAMP)

$(STAMP): requirements.txt $(PKGS)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps $(foreach p,$(dir $(PKGS)),-e $(p))
	grep -q AMENT_PREFIX_PATH $(VENV)/bin/activate || echo 'export AMENT_PREFIX_PATH="$$VIRTUAL_ENV"' >> $(VENV)/bin/activate
	touch $(STAMP)

demo: $(STAMP)
	$(PY) scripts/demo.py

$(RAY_STAMP): $(STAMP) requirements-ray.txt
	$(PY) -m pip install -q -r requirements-ray.txt
	touch $(RAY_STAMP)

# Every test that does not time the wall clock in two workers (a test file per worker at a time:
# its module fixtures are made once; every node stack on a private domain), then the tests marked
# wallclock (realtime episodes, stalls, deadlines, the stress test's busy loops) one at a time,
# collected from the files that mark any.
WALLCLOCK_FILES = $(shell grep -l 'wallclock' tests/test_*.py)
test: $(RAY_STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=30 -m 'not wallclock' tests
	$(PY) -m pytest -q --durations=20 -m wallclock $(WALLCLOCK_FILES)

# The unit tests start no ROS node and share nothing on disk but the compile cache (atomic
# renames), so they run in two worker processes (pytest-xdist).
test-fast: $(STAMP)
	$(PY) -m pytest -q -n 2 -m unit tests

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) ros2_ws/build ros2_ws/install ros2_ws/log .cache
