# RobotSlicer set-up and entry points. Everything runs in a local virtual environment (.venv).
#   make test    create .venv if needed, install, run the test suite
#   make demo    create .venv if needed, install, generate a synthetic CT pair and register it end to end
# The torch requirement is installed first so that pip does not pull a multi-GB CUDA build on CPU machines;
# override it for a GPU machine, e.g.  make test TORCH="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu126"

PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
SHARED ?= $(abspath ../shared)
PY := $(VENV)/bin/python
STAMP := $(VENV)/.robotslicer-installed

.PHONY: test demo bench bench-real lint install clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH)
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m ruff check RobotSlicer tests bench
	ROBOTSLICER_SHARED=$(SHARED) $(PY) -m pytest -q

demo: $(STAMP)
	$(VENV)/bin/robotslicer demo --out demo_output

bench: $(STAMP)
	ROBOTSLICER_SHARED=$(SHARED) $(PY) bench/robot_matching.py

# every method and the CPD / ICP peers on the real copd1 pair and two synthetic pairs (long: see bench/real_lung.py)
bench-real: $(STAMP)
	$(PY) -m pip install --quiet -e ".[bench]"
	ROBOTSLICER_SHARED=$(SHARED) $(PY) bench/real_lung.py --threads 1

lint: $(STAMP)
	$(PY) -m ruff check RobotSlicer tests bench

clean:
	rm -rf $(VENV) demo_output .pytest_cache
