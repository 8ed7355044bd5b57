# Two commands do everything on a fresh machine:
#   make test   create .venv if needed, install, run the whole test suite
#   make demo   create .venv if needed, install, run the demo on the bundled real-traffic bag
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

.PHONY: install test demo demo-sample replay-demo sample-bag demo-bag bench cv clean help

help:
	@echo "make test   - install into $(VENV) if needed and run the test suite"
	@echo "make demo   - install into $(VENV) if needed and run the demo (real Argoverse scenes)"
	@echo "make demo-sample - the same demo on the generated junction bag"
	@echo "make demo-bag - rebuild bags/argoverse_demo from ../shared"
	@echo "make bench  - run the benchmark scripts under bench/ (prints figures)"
	@echo "make cv     - 5-fold cross-validation by place of the shipped recipe and its baselines (~100 min here)"
	@echo "make sample-bag - rebuild bags/sample from generated scenes"
	@echo "make clean  - remove $(VENV) and build artefacts"

$(PY):
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "eqdrive_ros needs Python >= 3.11 (found " + sys.version.split()[0] + "); set PYTHON=python3.11")'
	$(PYTHON) -m venv $(VENV)
	touch $(VENV)/COLCON_IGNORE  # colcon/rosdep must not crawl the venv (its share/*/package.xml)

$(STAMP): $(PY) requirements.txt requirements-test.txt setup.py setup.cfg package.xml
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt -r requirements-test.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	$(PY) -m eqdrive_ros.ament_layout --prefix $(VENV)
	@touch $(STAMP)

install: $(STAMP)

test: install
	$(ROS_ENV) $(PY) -m pytest -q -rs

# The demo replays the bundled real-traffic bag (bags/argoverse_demo: 18 Argoverse 1
# scenes with their HD lanes, CC BY-NC-SA 4.0) through the predictor's logic offline,
# scores it, draws it, and scores the same scenes with eqdrive-eval and the baselines,
# reading the scenes from the bag itself: the two model rows agree (no train/serve skew).
# `make demo-sample` does the same on the generated junction bag (bags/sample).
DEMO_DIR ?= out/demo
SAMPLE_BAG := bags/sample
SAMPLE_SEED := 1
SAMPLE_SCENES := 9
DEMO_SCENES := sample-170 sample-2645 sample-3700 sample-3828 sample-3861 sample-4791 1642 3250 2172 844 880 1476
demo: install
	@$(MAKE) --no-print-directory replay-demo BAG=bags/argoverse_demo PANELS="$(addprefix --scene ,$(DEMO_SCENES))"

demo-sample: install
	@$(MAKE) --no-print-directory replay-demo BAG=$(SAMPLE_BAG) PANELS="--limit 9"

replay-demo:
	@rm -rf $(DEMO_DIR) && mkdir -p $(DEMO_DIR)
	@echo '+ eqdrive-bag replay $(BAG) --offline --ticks scored --record $(DEMO_DIR)/replay.predictions' && $(ROS_ENV) $(VENV)/bin/eqdrive-bag replay $(BAG) --offline --ticks scored --record $(DEMO_DIR)/replay.predictions --no-progress
	@echo '+ eqdrive-bag score $(DEMO_DIR)/replay.predictions --input $(BAG) --json $(DEMO_DIR)/score.json' && $(ROS_ENV) $(VENV)/bin/eqdrive-bag score $(DEMO_DIR)/replay.predictions --input $(BAG) --json $(DEMO_DIR)/score.json --no-progress
	@echo '+ eqdrive-bag plot $(DEMO_DIR)/replay.predictions --input $(BAG) -o $(DEMO_DIR)/scenes.png' && $(ROS_ENV) $(VENV)/bin/eqdrive-bag plot $(DEMO_DIR)/replay.predictions --input $(BAG) -o $(DEMO_DIR)/scenes.png $(PANELS) --no-progress
	@echo "== the same scenes scored by eqdrive-eval, with the baselines (scenes and lanes read from the bag):"
	@echo '+ eqdrive-eval --data $(BAG)' && $(ROS_ENV) $(VENV)/bin/eqdrive-eval --data $(BAG) --no-progress

# Rebuild bags/sample exactly as it was made (test_sample_bag checks the committed one).
sample-bag: install
	@rm -rf $(SAMPLE_BAG) build/sample-data
	@echo '+ eqdrive synth build/sample-data --scenes $(SAMPLE_SCENES) --seed $(SAMPLE_SEED)' && $(ROS_ENV) $(VENV)/bin/eqdrive synth build/sample-data --scenes $(SAMPLE_SCENES) --seed $(SAMPLE_SEED)
	@echo '+ eqdrive-bag convert build/sample-data/scenes -o $(SAMPLE_BAG) --map build/sample-data/hd_map --concat' && \
		$(ROS_ENV) $(VENV)/bin/eqdrive-bag convert build/sample-data/scenes -o $(SAMPLE_BAG) --map build/sample-data/hd_map --concat --no-progress

# Rebuild bags/argoverse_demo from ../shared (real Argoverse 1 scenes + their HD lanes;
# CC BY-NC-SA 4.0, see bags/argoverse_demo/LICENSE.md). The official sample scenes are
# renamed sample-<id> (their ids collide with other scenes of the shared set).
SHARED_AV1 ?= ../shared/data/argoverse1
DEMO_BAG := bags/argoverse_demo
demo-bag: install
	@test -d $(SHARED_AV1)/forecasting || { echo "make demo-bag needs the real data in $(SHARED_AV1)"; exit 1; }
	@rm -rf build/demo-data && mkdir -p build/demo-data/scenes
	@grep -v '^#' bags/argoverse_demo.scenes | while read -r f; do \
		case $$f in forecasting_sample/*) name=sample-$$(basename $$f);; *) name=$$(basename $$f);; esac; \
		cp $(SHARED_AV1)/$$f build/demo-data/scenes/$$name || exit 1; done
	@rm -rf build/argoverse_demo
	@echo '+ eqdrive-bag convert build/demo-data/scenes -o build/argoverse_demo --map $(SHARED_AV1)/hd_map --concat' && \
		$(ROS_ENV) $(VENV)/bin/eqdrive-bag convert build/demo-data/scenes -o build/argoverse_demo --map $(SHARED_AV1)/hd_map --concat --no-progress
	@mkdir -p $(DEMO_BAG) && rm -f $(DEMO_BAG)/*.mcap $(DEMO_BAG)/metadata.yaml && cp build/argoverse_demo/* $(DEMO_BAG)/  # LICENSE.md stays

bench: install
	@for b in bench/bench_*.py; do echo "== $$b"; $(ROS_ENV) $(PY) $$b || exit 1; done

# 5-fold cross-validation by place (models/README.md): every fold trains the shipped
# recipe, the MLP with lanes and the past-only MLP on the other folds' places (resumable:
# run it again after a stop), then every scene is scored by the fold that left it out.
# Two processes of one thread each (--jobs 2: ~100 min here with the time-shifted recipe);
# CV_OUT/CV_ARGS choose another run, e.g. CV_ARGS="--set goal_hidden=64".
# The fold models are scored with the shipped checkpoint's goal selection (SELECTION: the
# settings `eqdrive configure` wrote into models/eqdrive_av1.pt, config/train_av1.yaml).
CV_OUT ?= runs/cv_goal
CV_ARGS ?=
SELECTION ?= goal_select_r=0.25 goal_cover_m=2.0 goal_select_temperature=1.25 goal_select_refine=2 \
	goal_select_moves=64 goal_select_midpoints=true goal_select_centroid=1.0 goal_reach_m=30 goal_reach_speed_factor=1.5
cv: install
	@test -d $(SHARED_AV1)/forecasting || { echo "make cv needs the real data in $(SHARED_AV1)"; exit 1; }
	$(VENV)/bin/eqdrive-train --config config/train_av1.yaml --folds 5 --out $(CV_OUT) --jobs 2 --threads 1 $(CV_ARGS)
	$(VENV)/bin/eqdrive-eval --cv $(CV_OUT) --data $(SHARED_AV1)/forecasting --map $(SHARED_AV1)/hd_map \
		$(addprefix --set ,$(SELECTION)) --json $(CV_OUT)/eval.json

clean:
	rm -rf $(VENV) build *.egg-info
