# One virtual environment at .venv/ serves every target. It is made from the system interpreter
# with --system-site-packages so that Debian's ROS 1 Python packages stay importable (ROS node).
PYTHON_SYS ?= $(shell test -x /usr/bin/python3 && echo /usr/bin/python3 || echo python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint fuzz bench bench-calibration bench-kinfu bench-peers bench-sweep bench-sweep-full venv ros clean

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

# lint and format check first (seconds), then the suite; the layer contracts run inside it (tests/test_layers.py)
lint: $(STAMP)
	$(VENV)/bin/ruff check src tests bench tools
	$(VENV)/bin/ruff format --check src tests bench tools

test: $(STAMP) ros lint
	bash tools/system-deps.sh
	$(PY) -m pytest -q $(PYTEST_ARGS)

# the whole fuzz suite (300 byte-level mutants of ROS 1, mcap and sqlite3 smoke bags, 60+ semantic
# cases; a sample runs in make test): results table in bench/results/fuzz.md
fuzz: $(STAMP)
	$(PY) tests/fuzz.py --byte 300 --out bench/results/fuzz.md

bench: $(STAMP)
	$(PY) bench/assisted.py

# KinectFusion beside OpenCV 5 and Open3D 0.20 (the optional `peers` extra; Open3D needs libusb)
bench-peers: $(STAMP)
	@dpkg -s libusb-1.0-0 >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && apt-get install -y -qq libusb-1.0-0 >/dev/null; } || true
	$(PY) -m pip install -q -e '.[test,peers]'
	$(PY) bench/peers.py

# where a KinectFusion frame's time goes, kernel by kernel
bench-kinfu: $(STAMP)
	$(PY) bench/kinfu_breakdown.py

# a sample of the thesis grid on 1 and 2 Dask workers, extrapolated to the full grid
bench-sweep: $(STAMP)
	$(PY) bench/sweep.py

# the sample, then the whole thesis grid on 2 workers (~55 min here)
bench-sweep-full: $(STAMP)
	$(PY) bench/sweep.py --full

# simulates the 28 thesis scans (~2.5 min, 2.5 GB in /tmp) and scores the Assisted approach on each
bench-calibration: $(STAMP)
	$(PY) bench/calibration.py --dataset thesis

clean:
	rm -rf $(VENV) demo_out bench/out build
