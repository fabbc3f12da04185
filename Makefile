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

.PHONY: install test test-rust test-python demo bench clean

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

test: test-rust test-python

demo: install
	$(PY) -m piezolin demo --out $(DEMO_OUT)

# Benchmarks (not part of `make test`): criterion in Rust, batch throughput from Python.
bench: install
	cargo bench -p piezolin-bench
	$(PY) bench/python_throughput.py

clean:
	cargo clean
	rm -rf .venv $(DEMO_OUT)
