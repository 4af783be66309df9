# `make demo` and `make test` install whatever is missing first (see README).
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEBIAN_PACKAGES := libcgal-demo dataset-fashion-mnist
TORCH := torch==2.13.0

.PHONY: install debian demo lint test test-all sweep sweep-medium sweep-seeds clean-cache

install: debian $(STAMP)

# Debian data packages: installed through apt-get when root or sudo is available.
debian:
	@missing=$$(for p in $(DEBIAN_PACKAGES); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | \
	  grep -q "ok installed" || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; elif command -v sudo >/dev/null; then SUDO=sudo; \
	  else echo "missing Debian packages: run 'apt-get install $$missing' as root" >&2; exit 1; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

# torch first and pinned: an unpinned torch would pull a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH)
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: install
	$(PY) -m sn.run task=temporal model=dirac experiment=quick

lint: install
	$(VENV)/bin/ruff check sn tests
	$(VENV)/bin/ruff format --check sn tests

test: install
	$(PY) -m pytest -q

# Every test, slow ones included (pyproject.toml's addopts excludes them from `make test`).
test-all: install
	$(PY) -m pytest -q -m "slow or not slow"

sweep: install
	$(PY) -m sn.run --multirun --config-dir sweeps --config-name temporal_models experiment=quick

sweep-medium: install
	$(PY) -m sn.run --multirun --config-dir sweeps --config-name temporal_medium

sweep-seeds: install
	$(PY) -m sn.run --multirun --config-dir sweeps --config-name temporal_seeds

clean-cache:
	rm -rf "$${XDG_CACHE_HOME:-$$HOME/.cache}/sn"
