# flapping_flight: every target bootstraps .venv first (idempotent; re-runs only when the lock,
# setup.py or package.xml changed). Needs nothing but Python 3.11 on the machine.
PYTHON ?= python3.11
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.flapping_flight-installed
PIP_VERSION := 26.3
PYTEST_ARGS ?=

export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export RMW_IMPLEMENTATION ?= rmw_fastrtps_cpp

.PHONY: all venv test demo bench lint lock clean

all: test

$(VPY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(VPY) requirements.lock setup.py package.xml
	$(VPY) -m pip install --quiet --disable-pip-version-check pip==$(PIP_VERSION)
	$(VPY) -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(VPY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

venv: $(STAMP)

test: $(STAMP)
	$(VPY) -m pytest $(PYTEST_ARGS)

# The main job (issue 9): graph up in lockstep with the recorder, takeoff, hover, escape/trigger,
# landing, analysis. DEMO_ARGS passes options (--realtime, --seed N, --out DIR, --skip-analysis).
DEMO_ARGS ?=
demo: $(STAMP)
	$(VENV)/bin/flapping-flight demo $(DEMO_ARGS)

lint: $(STAMP)
	$(VPY) -m pytest test/test_lint.py

bench: $(STAMP)
	@for b in bench/*.py; do echo "== $$b"; $(VPY) $$b || exit 1; done

# `pip freeze` also lists the egg-info folders that the ros-* wheels carry for the ROS packages
# inside them (std_msgs==5.3.6, rclpy==7.1.5, ...): they are not PyPI distributions and have no
# RECORD, so keep only what pip installed. The +cpu local version of the torch wheel goes too.
define LOCK_FILTER
import importlib.metadata as md, sys
for line in sys.stdin:
    name = line.split('==')[0].split(' @ ')[0].strip()
    if md.distribution(name).read_text('RECORD') is not None:
        sys.stdout.write(line)
endef
export LOCK_FILTER

lock: $(VPY)
	$(VPY) -m pip install --quiet pip==$(PIP_VERSION)
	$(VPY) -m pip install --quiet -r requirements.in
	$(VPY) -m pip freeze --exclude-editable > requirements.lock.tmp
	$(VPY) -c "$$LOCK_FILTER" < requirements.lock.tmp | sed 's/+cpu$$//' > requirements.lock.new
	rm requirements.lock.tmp
	@# Replace the lock only when it changed (its date is what triggers a reinstall).
	if cmp -s requirements.lock.new requirements.lock; then rm requirements.lock.new; \
	else mv requirements.lock.new requirements.lock; fi

clean:
	rm -rf $(VENV) build install log *.egg-info
