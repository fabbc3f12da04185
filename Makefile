# piezolin: `make test` runs every test, `make demo` runs the complete open-loop demo.
# Both set themselves up: without an active virtual environment they create .venv here.
SHELL := /bin/bash

ifdef VIRTUAL_ENV
VENV := $(VIRTUAL_ENV)
else
VENV := $(CURDIR)/.venv
endif
PY := $(VENV)/bin/python
DEMO_OUT ?= demo-out

# The oldest Python pyproject.toml declares (requires-python), found through pyenv if there.
OLDEST_PYTHON := 3.10
OLDEST_VENV := $(CURDIR)/.venv-py$(OLDEST_PYTHON)

.PHONY: install test test-rust test-python test-oldest-python demo bench clean

$(PY):
	python3 -m venv $(VENV)

# Builds the Rust extension (release profile, see pyproject.toml) and installs the package
# with its test dependencies, in editable mode.
install: $(PY)
	$(PY) -m pip install --quiet -e '.[test]'

test-rust:
	cargo fmt --all --check
	cargo test --workspace
	cargo test -p piezolin-core --no-default-features
	cargo clippy --workspace --all-targets -- -D warnings
	cargo clippy -p piezolin-core --no-default-features --all-targets -- -D warnings

test-python: install
	$(PY) -m mypy.stubtest piezolin._native
	$(PY) -m mypy python/piezolin bench
	$(PY) -m pytest

# The package installed on the oldest declared Python, imported, and its main paths run.
test-oldest-python:
	@py=$$(PYENV_VERSION=$$(pyenv versions --bare 2>/dev/null | grep -m1 '^$(OLDEST_PYTHON)\.') \
	       pyenv which python$(OLDEST_PYTHON) 2>/dev/null || command -v python$(OLDEST_PYTHON)); \
	if [ -z "$$py" ]; then echo "no Python $(OLDEST_PYTHON) found (pyenv or PATH): it is the oldest one pyproject.toml declares"; exit 1; fi; \
	[ -x $(OLDEST_VENV)/bin/python ] || $$py -m venv $(OLDEST_VENV)
	$(OLDEST_VENV)/bin/python -m pip install --quiet .
	cd tests && $(OLDEST_VENV)/bin/python smoke_oldest_python.py

test: test-rust test-python test-oldest-python

demo: install
	$(PY) -m piezolin demo --out $(DEMO_OUT)

# Benchmarks (not part of `make test`): criterion in Rust, batch throughput from Python.
bench: install
	cargo bench -p piezolin-bench
	$(PY) bench/python_throughput.py

clean:
	cargo clean
	rm -rf .venv $(OLDEST_VENV) $(DEMO_OUT)
