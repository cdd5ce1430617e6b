# VLPSA: `make demo` runs one recorded episode of the full stack in simulation,
# `make test` runs the whole suite (`make test-core`: without the SafeLIBERO harness's). Both
# create .venv (Python 3.12) when it is missing and install the pinned dependencies of
# requirements.lock.

SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
UV := $(VENV)/bin/uv
UV_VERSION := 0.9.5
PYTHON312 ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12; do \
	  if "$$p" -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1; then echo "$$p"; break; fi; done)
SYSTEM_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri
PROTOS := $(wildcard proto/vlpsa/v1/*.proto)
INSTALLED := $(VENV)/.installed
GENERATED := vlpsa/v1/__init__.py

.PHONY: setup demo test test-core test-safelibero safelibero-setup lint clean system-deps mcap-info

setup: $(INSTALLED) $(GENERATED)

system-deps:
	@dpkg -s $(SYSTEM_PACKAGES) >/dev/null 2>&1 || { \
	  echo "installing system packages for offscreen rendering: $(SYSTEM_PACKAGES)"; \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq $(SYSTEM_PACKAGES); \
	  else echo "run: sudo apt-get install $(SYSTEM_PACKAGES)"; exit 1; fi; }

$(INSTALLED): requirements.lock pyproject.toml | system-deps
	@test -n "$(PYTHON312)" || { echo "Python 3.12 not found: install it or pass PYTHON312=/path/to/python3.12"; exit 1; }
	@test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check uv==$(UV_VERSION)
	$(UV) pip install -q --python $(PY) -r requirements.lock
	$(UV) pip install -q --python $(PY) --no-deps -e .
	@touch $@

$(GENERATED): $(PROTOS) vlpsa/runtime/protogen.py $(INSTALLED)
	$(PY) -m vlpsa.runtime.protogen

# A second, independent MCAP reader for the recordings (Foxglove's Go library; needs Go).
MCAP_INFO := $(VENV)/bin/vlpsa-mcap-info
mcap-info: $(MCAP_INFO)

$(MCAP_INFO): tools/mcap-info/main.go tools/mcap-info/go.mod tools/mcap-info/go.sum | $(INSTALLED)
	cd tools/mcap-info && go build -trimpath -o $(abspath $@) .

demo: setup
	$(VENV)/bin/vlpsa demo $(ARGS)

lint: setup
	$(VENV)/bin/ruff check .

# The whole suite: the project's tests, then the SafeLIBERO harness's in its own environment
# (benchmarks/safelibero/.venv, built by its setup.sh; its CI smoke run is tests/test_ci_smoke.py).
test: test-core test-safelibero

test-core: setup lint
	$(PY) -m pytest $(PYTEST_ARGS)

SAFELIBERO := benchmarks/safelibero
SAFELIBERO_INSTALLED := $(SAFELIBERO)/.venv/.installed

safelibero-setup: $(SAFELIBERO_INSTALLED)

$(SAFELIBERO_INSTALLED): $(SAFELIBERO)/setup.sh $(SAFELIBERO)/requirements.txt $(SAFELIBERO)/requirements.lock
	@test -n "$(PYTHON312)" || { echo "Python 3.12 not found: install it or pass PYTHON312=/path/to/python3.12"; exit 1; }
	PYTHON=$(PYTHON312) $(SAFELIBERO)/setup.sh
	@touch $@

# The vlpsa arms' filter runs under the main .venv (benchmarks/safelibero/vlpsa_server.py).
test-safelibero: setup safelibero-setup
	cd $(SAFELIBERO) && .venv/bin/python -m pytest $(SAFELIBERO_PYTEST_ARGS)

clean:
	rm -rf $(VENV) vlpsa/v1 .pytest_cache .ruff_cache
