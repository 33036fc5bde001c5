# drivefed — every target bootstraps .venv itself on a fresh machine.
# CONFIG defaults to every experiment in scenarios/ (scenarios/*.toml).
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# Extras installed by every target: the test tools and the Flower runner (its tests run in CI).
# A lighter install without Flower: make setup EXTRAS=test
EXTRAS ?= test,flower
CONFIG ?= $(sort $(wildcard scenarios/*.toml))
# Worker processes of the scenario sweep, and experiments trained or replayed at once (default all cores;
# a training on Flower runs alone, after the others). RUNNER names where the work runs:
# ray = the scenario batches on Ray (train stays in-process); inprocess|flower = the federation.
JOBS ?= $(shell nproc 2>/dev/null || echo 1)
# Test workers (pytest-xdist; whole files to a worker, so a module's fixtures are built once),
# the longest files first (tests/conftest.py LONGEST_FIRST; xdist would order them by test count).
# The Flower tests mostly wait on their processes: two workers more than cores fill that time (2 cores:
# 8 min 35 s of tests with 4 workers, 12 min with 3; 5 min 53 s with 4 once each ran its libraries one thread each).
TEST_JOBS ?= $(shell echo $$(( $$(nproc 2>/dev/null || echo 1) + 2 )))
# The stamp names the pyproject hash, so changing dependencies reinstalls.
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-10)-$(EXTRAS)

.PHONY: setup scenarios train replay vtypes traffic reproduce docs bench test clean

# Python writes each module's bytecode on its first import (the install compiles nothing, below): a
# PYTHONDONTWRITEBYTECODE in the caller's environment would make every process compile torch and the package
# again (importing the train pipeline: 8 CPU-s without bytecode, 4 with, measured), and the test suite starts
# ~200 of them (the CLI as a user runs it). The targets run without it.
unexport PYTHONDONTWRITEBYTECODE

setup: $(STAMP)

# The venv's pip first (Python 3.11 ships pip 23.2, whose scan of the index pages took ~10 s more of the
# install here than this pip's). --no-compile: Python writes each module's bytecode the first time it is
# imported: the test suite imports a third of what is installed (4.6k of 14k files, ~15 s of CPU to
# compile); compiling all of it up front took 26 s on 2 cores (pip does it on one core: ~50 s).
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q pip==26.3.1
	$(PY) -m pip install -q --no-compile -e '.[$(EXTRAS)]'
	@rm -f $(VENV)/.installed-*
	@touch $@

scenarios: $(STAMP)
	$(PY) -m sim generate --jobs $(JOBS) $(if $(filter ray,$(RUNNER)),--runner ray) $(CONFIG)

train: $(STAMP)
	$(PY) -m federated train --jobs $(JOBS) $(CONFIG) $(if $(filter-out ray,$(RUNNER)),--runner $(RUNNER))

replay: $(STAMP)
	$(PY) -m federated replay --jobs $(JOBS) $(CONFIG)

# The calibrated cars of the real-data experiment as SUMO ACC vTypes (docs/networks.md), when it is in CONFIG
VTYPES ?= $(filter %/exp3_openacc.toml,$(CONFIG))
vtypes: $(STAMP)
	$(foreach c,$(VTYPES),$(PY) -m sim export-vtypes $(c) &&) true

# The traffic experiments (docs/networks.md): every (AV class, penetration) of each, traffic.json and traffic.md;
# the shipped two unless CONFIG was given (make reproduce CONFIG=mine.toml runs only that)
# and the ring and the on-ramp with calibrated OpenACC cars, once exp3_openacc is trained (its metrics.json holds their laws)
ifeq ($(origin CONFIG),file)
NETWORKS ?= scenarios/networks/exp5_ring.toml scenarios/networks/exp6_merge.toml
OPENACC_NETWORKS ?= scenarios/networks/exp5_ring_openacc.toml scenarios/networks/exp6_merge_openacc.toml
endif
traffic: $(STAMP)
	$(foreach c,$(NETWORKS),$(PY) -m sim traffic --jobs $(JOBS) $(c) &&) true
	@for c in $(OPENACC_NETWORKS); do \
	  if test -f "$${DRIVEFED_RESULTS:-results}/exp3_openacc/metrics.json"; then $(PY) -m sim traffic --jobs $(JOBS) $$c || exit 1; \
	  else echo "$$c: skipped (its cars' laws come from exp3_openacc: make train CONFIG=scenarios/exp3_openacc.toml)"; fi; done

reproduce: $(STAMP)
	$(MAKE) scenarios train replay vtypes traffic docs CONFIG="$(CONFIG)" NETWORKS="$(NETWORKS)" \
	  OPENACC_NETWORKS="$(OPENACC_NETWORKS)"

# docs/results.md and the README's results table from every results/<exp>/ (DRIVEFED_RESULTS respected) when it
# holds every experiment of scenarios/; else the page of what there is in results/results.md
docs: $(STAMP)
	$(PY) -m federated docs

bench: $(STAMP)
	$(PY) -m benchmarks

test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder

clean:
	rm -rf $(VENV) .pytest_cache
