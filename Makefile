# Every target builds .venv from pyproject.toml first, so each works on a fresh clone.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-realtime test-socketcan bench lint clean hub vcan

# The dev extra brings the emulator extra (numba), which the tests and the demo run, and the hub.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/servo-tune demo --plant montech-belt --report out/demo

# two workers, a module per worker at a time (tests/conftest.py groups them); the CPU-hog tests alone after
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup -m 'not cpu_hogs and not realtime'
	$(PY) -m pytest -q -m 'cpu_hogs and not realtime'

# the CSP master at 1 ms SYNC in its own process against the real-time limits of issue 14 (alone, 10 s;
# not in make test: on this 2-core machine about one SYNC a minute is still answered late)
test-realtime: $(STAMP)
	$(PY) -m pytest -q -m realtime

# emulator, tuner and candump on a real vcan0 inside a QEMU VM (needs root; about 7 minutes)
test-socketcan: $(STAMP)
	.ci/socketcan/run.sh

bench: $(STAMP)
	$(PY) -m benchmarks.run

# cross-process CAN without vcan: a python-can-remote hub, bound to 127.0.0.1 only
hub: $(STAMP)
	$(PY) -m can_remote -i virtual -c hub -H 127.0.0.1

# a virtual SocketCAN interface (Linux with vcan support, as root)
vcan:
	ip link add dev vcan0 type vcan 2>/dev/null || true
	ip link set vcan0 txqueuelen 10000
	ip link set up vcan0

lint: $(STAMP)
	$(VENV)/bin/ruff check drive_emulator tuner_host tests benchmarks
	$(VENV)/bin/ruff format --check drive_emulator tuner_host tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info
