# softsmith: every target creates .venv and installs the project from this repo's files when missing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test test-faults test-slow soak ci-system-deps lint bench study clean-venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# The main job: the whole distributed stack (router + services over Zenoh on 127.0.0.1; the simulated arm
# behind virtual tracker and servo devices driven by the real drivers), 60 s of the paper's protocol in
# real time with the learned predictor (LDN-3) at high gain, the Rerun recording and the MCAP in
# runs/<id>/, and the baseline of the same seed (in process) beside it.
run: $(STAMP)
	$(BIN)/softsmith up --method ldn3 --gain high --compare-baseline

# The tests run on $(WORKERS) pytest-xdist workers: whole files per worker in the fast stage (a file's module
# fixtures - routers, stacks - are set up once), single tests in the faults stage (a few long real-time runs,
# mostly waiting on the clock). The numba kernels are compiled once before the workers start (tests/conftest.py).
WORKERS ?= 2

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(WORKERS) --dist loadfile

# CI's second stage: fault injection, the secured stack in processes, supervised `up`, the pty end to end
# (real time, several processes each: minutes, not seconds)
test-faults: $(STAMP)
	$(BIN)/python -m pytest -q -m faults -n $(WORKERS) --dist load

# the slow stage: the web viewer's browser test needs Debian's chromium, installed first when missing
test-slow: $(STAMP) chromium
	$(BIN)/python -m pytest -q -m slow

# the 10-minute real-time soak (not in CI)
soak: $(STAMP)
	$(BIN)/python -m pytest -q -s -m slow tests/deploy/test_soak.py

# system packages a CI machine needs beyond Python and make; none yet. The hook for the headless-browser
# test of the viewer, which needs Debian's chromium: `apt-get install -y --no-install-recommends chromium`.
ci-system-deps:
	@echo "ci-system-deps: nothing to install"

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python -m bench

study: $(STAMP)
	$(BIN)/softsmith study

clean-venv:
	rm -rf $(VENV)

# Debian's chromium, for the headless-browser test of the web viewer in the slow stage (make test-slow;
# tests/services/test_viz.py). Needs root and the Debian mirror; does nothing when chromium is already there.
.PHONY: chromium
chromium:
	command -v chromium >/dev/null || (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium)
