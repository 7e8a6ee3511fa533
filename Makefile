# The README's two commands: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test system-deps peers clean-venv

# Python environment: the package in editable mode with every extra. Redone when pyproject changes.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[sim,train,dev,ray]'
	touch $(STAMP)

# Debian packages (headless rendering, RTSP server for the tests); installs only what is missing.
system-deps:
	@bash scripts/system-deps.sh

# Independent protocol peers for the tests (MAVSDK-Python, pyparrot), each in its own venv under .peers/.
peers:
	@bash scripts/peers.sh

# --force: `follower demo` does not replace an earlier run's runs/demo/ without it.
demo: $(STAMP) system-deps
	$(VENV)/bin/follower demo --force

# Two workers for all but the HIL flights: most tests wait on real sockets and clocks. Then the flights,
# one at a time and alone: they run in real time and a test beside them would take the CPU their frame
# age and inference deadline need (tests/hil/conftest.py). The slowest tests are listed, to keep the
# suite well under 15 min.
test: $(STAMP) system-deps peers
	$(VENV)/bin/python -m pytest -q -n 2 -m "not hil" --durations=15
	$(VENV)/bin/python -m pytest -q -m hil --durations=5

clean-venv:
	rm -rf $(VENV) .peers
