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

.PHONY: install test demo sample-bag bench clean help

help:
	@echo "make test   - install into $(VENV) if needed and run the test suite"
	@echo "make demo   - install into $(VENV) if needed and run the demo"
	@echo "make bench  - run the benchmark scripts under bench/ (prints figures)"
	@echo "make sample-bag - rebuild bags/sample from generated scenes"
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

# The demo replays the bundled sample bag (bags/sample: generated junction scenes, no
# real data) through the predictor's logic offline, scores it, draws it, and scores the
# same scenes directly with eqdrive-eval: the two tables agree (no train/serve skew).
DEMO_DIR ?= out/demo
SAMPLE_BAG := bags/sample
SAMPLE_SEED := 1
SAMPLE_SCENES := 9
demo: install
	@rm -rf $(DEMO_DIR) && mkdir -p $(DEMO_DIR)
	@echo '+ eqdrive-bag replay $(SAMPLE_BAG) --offline --record $(DEMO_DIR)/sample.predictions --no-progress' && $(ROS_ENV) $(VENV)/bin/eqdrive-bag replay $(SAMPLE_BAG) --offline --record $(DEMO_DIR)/sample.predictions --no-progress
	@echo '+ eqdrive-bag score $(DEMO_DIR)/sample.predictions --input $(SAMPLE_BAG) --json $(DEMO_DIR)/score.json' && $(ROS_ENV) $(VENV)/bin/eqdrive-bag score $(DEMO_DIR)/sample.predictions --input $(SAMPLE_BAG) --json $(DEMO_DIR)/score.json --no-progress
	@echo '+ eqdrive-bag plot $(DEMO_DIR)/sample.predictions --input $(SAMPLE_BAG) -o $(DEMO_DIR)/scenes.png --limit 9' && $(ROS_ENV) $(VENV)/bin/eqdrive-bag plot $(DEMO_DIR)/sample.predictions --input $(SAMPLE_BAG) -o $(DEMO_DIR)/scenes.png --limit 9 --no-progress
	@echo "== the same scenes scored directly (eqdrive-eval on the CSVs the bag was made from):"
	@$(ROS_ENV) $(VENV)/bin/eqdrive synth $(DEMO_DIR)/data --scenes $(SAMPLE_SCENES) --seed $(SAMPLE_SEED) > /dev/null
	@echo '+ eqdrive-eval --data $(DEMO_DIR)/data/scenes --map $(DEMO_DIR)/data/hd_map --no-progress' && $(ROS_ENV) $(VENV)/bin/eqdrive-eval --data $(DEMO_DIR)/data/scenes --map $(DEMO_DIR)/data/hd_map --no-progress

# Rebuild bags/sample exactly as it was made (test_sample_bag checks the committed one).
sample-bag: install
	@rm -rf $(SAMPLE_BAG) build/sample-data
	@echo '+ eqdrive synth build/sample-data --scenes $(SAMPLE_SCENES) --seed $(SAMPLE_SEED)' && $(ROS_ENV) $(VENV)/bin/eqdrive synth build/sample-data --scenes $(SAMPLE_SCENES) --seed $(SAMPLE_SEED)
	@echo '+ eqdrive-bag convert build/sample-data/scenes -o $(SAMPLE_BAG) --map build/sample-data/hd_map --concat' && \
		$(ROS_ENV) $(VENV)/bin/eqdrive-bag convert build/sample-data/scenes -o $(SAMPLE_BAG) --map build/sample-data/hd_map --concat --no-progress

bench: install
	@for b in bench/*.py; do echo "== $$b"; $(ROS_ENV) $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
