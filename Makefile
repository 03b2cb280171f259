# The repository's two-command contract: `make engage` and `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
ENGAGE_ARGS ?=
# pytest-xdist workers for make test: most tests wait on sockets, engagements and child
# processes, so two workers on CI's two cores halve the suite's wall time. TEST_WORKERS=0
# runs it in one process.
TEST_WORKERS ?= 2

.PHONY: install engage mosquitto chromium test test-fast lint calibration results tables robustness \
	learned-evader check-results clean

install: $(STAMP)

# torch is pinned by constraints.txt (the CPU build on this machine's disk); the package
# itself accepts a range. --find-links makes the local wheel win where pip's config lacks it.
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt --find-links /opt/wheels -e '.[dev]'
	touch $(STAMP)

engage: install
	$(VENV)/bin/swarmctl engage --scenario 5v2 $(ENGAGE_ARGS)

# The broker the MQTT tests start on a free loopback port comes from Debian.
mosquitto:
	@command -v mosquitto >/dev/null || { \
	  echo "installing mosquitto (Debian) for the MQTT tests"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mosquitto; }

# The web view's browser test drives Debian's chromium through Playwright (the python
# package comes with the dev extra; Playwright's own browser download is never used).
chromium:
	@command -v chromium >/dev/null || [ -x /usr/bin/chromium ] || { \
	  echo "installing chromium (Debian) for the web view's browser test"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }

# ruff, then mypy over the four packages (its configuration is pyproject's [tool.mypy]).
lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

test: install mosquitto chromium lint
	$(VENV)/bin/pytest -q -n $(TEST_WORKERS) --dist worksteal

# The suite without the tests marked slow (long end-to-end runs): a quick check.
test-fast: install mosquitto chromium lint
	$(VENV)/bin/pytest -q -n $(TEST_WORKERS) --dist worksteal -m "not slow"

# The calibration table of docs/calibration.md (1000 episodes per scenario, seed 0).
calibration: install
	$(VENV)/bin/swarmctl eval --scenario all --policy heuristic,intercept --episodes 1000 \
	  --seed 0 --markdown docs/calibration-table.md

# The results' targets write the same RESULTS.md: never in parallel (make -j).
.NOTPARALLEL:

# RESULTS.md whole, from the shipped checkpoints: the paper's tables and figures, the
# robustness matrix and transfer table, team loss by time and the learned evader, then a
# check that every saved row flew the checkpoints shipped now. 1045 s (17.4 minutes) of
# this 2-core machine, the matrix 9.3 of them (BENCHMARKS); each part has its own target below.
results: tables robustness learned-evader
	$(PY) scripts/check_results.py

# The paper's Tables 2-4 and the figures (1000 episodes per policy and scenario, seed 0).
tables: install
	$(PY) scripts/make_results.py

# The robustness matrix and the team-size transfer table (issue 12; docs/results/robustness.md
# and docs/results/robustness/*.json), then RESULTS.md reassembled around them: 200 episodes
# per cell, 18 minutes of worker time, 9.3 of wall with two workers here. The team-loss-by-time
# table (docs/results/team-loss.md) comes with it: about two minutes more, and the reach
# bound beside the matrix's scripted evaders (docs/results/reach-bound.md): about one.
robustness: install
	$(PY) scripts/robustness.py
	$(PY) scripts/team_loss_results.py
	$(PY) scripts/reach_bound.py
	$(PY) scripts/make_results.py --assemble

# Every pursuer against the threat evader, the dash and the shipped learned evaders.
learned-evader: install
	$(PY) scripts/learned_evader_results.py
	$(PY) scripts/make_results.py --assemble

# Whether every saved table is the shipped checkpoints' (flies nothing: seconds).
check-results: install
	$(PY) scripts/check_results.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
