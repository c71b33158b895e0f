# One virtual environment at .venv/ serves every target. It is made from the system interpreter
# with --system-site-packages so that Debian's ROS 1 Python packages stay importable (ROS node).
PYTHON_SYS ?= $(shell test -x /usr/bin/python3 && echo /usr/bin/python3 || echo python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench bench-calibration venv ros clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON_SYS) -m venv --system-site-packages $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/shelfscan demo demo_out

# Debian's ROS 1 packages (installed when missing and root) and the generated service module
ros: $(STAMP)
	bash ros/setup.sh $(PY)

test: $(STAMP) ros
	$(PY) -m pytest -q $(PYTEST_ARGS)

bench: $(STAMP)
	$(PY) bench/assisted.py

# simulates the 28 thesis scans (~2.5 min, 2.5 GB in /tmp) and scores the Assisted approach on each
bench-calibration: $(STAMP)
	$(PY) bench/calibration.py --dataset thesis

clean:
	rm -rf $(VENV) demo_out bench/out build
