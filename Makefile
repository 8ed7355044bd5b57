# Two commands do everything on a fresh machine:
#   make test   create .venv if needed, install, run the whole test suite
#   make demo   create .venv if needed, install, run the demo on the bundled sample
# Installing is skipped when nothing it depends on changed (stamp file in .venv).

SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.eqdrive-installed
ABS_VENV := $(abspath $(VENV))

# The environment ROS needs here: DDS on localhost only, a domain id unique to this run
# (0..101 are the safe ids on Linux; the run's PID spreads concurrent runs), logs in a
# temporary dir, and the ament index of the venv.
ROS_ENV = ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
	ROS_DOMAIN_ID=$$(( $$$$ % 100 + 1 )) \
	ROS_LOG_DIR=$$(mktemp -d -t eqdrive-roslog.XXXXXX) \
	RMW_IMPLEMENTATION=rmw_fastrtps_cpp \
	AMENT_PREFIX_PATH=$(ABS_VENV) \
	VIRTUAL_ENV=$(ABS_VENV) \
	PATH=$(ABS_VENV)/bin:$$PATH

.PHONY: install test demo bench clean help

help:
	@echo "make test   - install into $(VENV) if needed and run the test suite"
	@echo "make demo   - install into $(VENV) if needed and run the demo"
	@echo "make bench  - run the benchmark scripts under bench/ (prints figures)"
	@echo "make clean  - remove $(VENV) and build artefacts"

$(PY):
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "eqdrive_ros needs Python >= 3.11 (found " + sys.version.split()[0] + "); set PYTHON=python3.11")'
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(PY) requirements.txt requirements-test.txt setup.py setup.cfg package.xml
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt -r requirements-test.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	$(PY) -m eqdrive_ros.ament_layout --prefix $(VENV)
	@touch $(STAMP)

install: $(STAMP)

test: install
	$(ROS_ENV) $(PY) -m pytest -q -rs

# Until the bag tool lands (issue #5), the demo scores the shipped model against the
# baselines on generated junction scenes and draws them (no real data involved).
DEMO_DIR ?= out/demo
demo: install
	$(ROS_ENV) $(VENV)/bin/eqdrive synth $(DEMO_DIR)/data --scenes 12 --seed 1
	$(ROS_ENV) $(VENV)/bin/eqdrive-eval --data $(DEMO_DIR)/data/scenes --map $(DEMO_DIR)/data/navmap \
		--json $(DEMO_DIR)/eval.json --no-progress
	$(ROS_ENV) $(VENV)/bin/eqdrive-plot --data $(DEMO_DIR)/data/scenes --map $(DEMO_DIR)/data/navmap \
		--limit 6 -o $(DEMO_DIR)/scenes.png

bench: install
	@for b in bench/*.py; do echo "== $$b"; $(ROS_ENV) $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
