# pedmtl_ros: `make test` and `make demo` set everything up from a fresh clone.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.requirements-stamp
BUILD_STAMP := install/.colcon-stamp
SOURCES := $(shell find pedmtl_ros config resource launch bags -type f -not -name '*.pyc' 2>/dev/null) \
	setup.py setup.cfg package.xml

# the venv is an ament prefix (message packages, rclpy); so is the colcon install
export AMENT_PREFIX_PATH := $(CURDIR)/install/pedmtl_ros:$(CURDIR)/$(VENV)
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)
export PYTHONUNBUFFERED := 1
# run the colcon-installed copy, as `ros2 run` would
INSTALLED := PYTHONPATH=$(CURDIR)/install/pedmtl_ros/lib/python3.11/site-packages \
	$(CURDIR)/install/pedmtl_ros/lib/pedmtl_ros

.PHONY: install test demo bench node-latency soak soak-ci lint mutation clean

install: $(BUILD_STAMP)

$(STAMP): requirements.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@touch $(VENV)/COLCON_IGNORE
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	@touch $@

$(BUILD_STAMP): $(STAMP) $(SOURCES)
	$(VENV)/bin/colcon --log-base log build --paths . --build-base build \
		--install-base install --event-handlers console_direct-
	@touch $@

test: install
	$(PY) -m pytest -q test

demo: install
	$(INSTALLED)/pedmtl demo bags/pedmtl_demo --out out

bench: install
	@mkdir -p out
	$(INSTALLED)/pedmtl bench --config edge --repeats 10 --warmup 2 --plot out/bench_edge.png --json > out/bench_edge.json
	$(INSTALLED)/pedmtl bench --config paper --repeats 5 --warmup 1 --plot out/bench_paper.png --json > out/bench_paper.json
	$(PY) -c "import json, sys; sys.path.insert(0, '.'); from pedmtl_ros.bench import format_stages, format_table; [print(n, format_table(r), format_stages(r), sep='\n\n') for n in ('edge', 'paper') for r in [json.load(open(f'out/bench_{n}.json'))]]"

# the node on the replayed demo bag at 10 and 30 Hz: latency, node overhead, drops (issue #6),
# as recorded (JPEG, the compressed transport) and decoded first (raw bgr8, the node's default
# transport; 675 KiB frames, so both ends take the shipped Fast DDS profile)
# (a measurement: the later runs go on when one misses a soak bar)
node-latency: install
	-$(INSTALLED)/pedmtl soak bags/pedmtl_demo --seconds 60 --rate 10 --out out/node-10hz
	-$(INSTALLED)/pedmtl soak bags/pedmtl_demo --seconds 60 --rate 30 --out out/node-30hz
	-FASTRTPS_DEFAULT_PROFILES_FILE=$(CURDIR)/config/fastdds_large_images.xml \
		$(INSTALLED)/pedmtl soak bags/pedmtl_demo --raw --seconds 60 --rate 10 \
		--out out/node-raw-10hz
	FASTRTPS_DEFAULT_PROFILES_FILE=$(CURDIR)/config/fastdds_large_images.xml \
		$(INSTALLED)/pedmtl soak bags/pedmtl_demo --raw --seconds 60 --rate 30 \
		--out out/node-raw-30hz

# 10 minutes at 30 Hz (RELIABILITY.md); CI runs the 60 s version
soak: install
	$(INSTALLED)/pedmtl soak bags/pedmtl_demo --seconds 600 --rate 30 --out out

soak-ci: install
	$(INSTALLED)/pedmtl soak bags/pedmtl_demo --seconds 60 --rate 30 --out out/soak-ci

# mutation testing of the core modules against their own test modules (setup.cfg [mutmut]);
# not part of make test: about 5 min on 2 cores. One OpenMP thread: a forked test run that
# inherits a thread pool spins in it until its CPU limit, which mutmut would count as a kill
mutation: install
	@$(PY) -c 'import mutmut' 2>/dev/null || $(PY) -m pip install --quiet --disable-pip-version-check mutmut
	-OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(VENV)/bin/mutmut run --max-children 2
	$(VENV)/bin/mutmut export-cicd-stats && cat mutants/mutmut-cicd-stats.json
	$(VENV)/bin/mutmut results

lint: install
	$(PY) -m pytest -q test/test_flake8.py test/test_pep257.py

clean:
	rm -rf build install log out mutants
