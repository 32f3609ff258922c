# Two entry points for a fresh machine (see README): `make demo` and `make test`.
# Everything lives in a private virtual environment, .venv, built from pyproject.toml.

VENV   ?= .venv
PYTHON ?= python3
BIN    := $(VENV)/bin
export VIRTUAL_ENV := $(abspath $(VENV))

BASE   := $(VENV)/.base-stamp
ENGINE := $(VENV)/.engine-stamp

.PHONY: all demo test test-rust test-python test-slow bench clean

all: $(ENGINE)

$(BASE):
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip 'maturin>=1.5,<2'
	touch $@

# Build the Rust engine into the venv (and install the package's dependencies).
$(ENGINE): $(BASE) pyproject.toml Cargo.toml $(wildcard src/*.rs src/*/*.rs)
	$(BIN)/maturin develop --release --extras test -q
	touch $@

demo: $(ENGINE)
	$(BIN)/siloflow demo --out runs/demo

test: test-rust test-python

test-rust:
	cargo test --release -q

test-python: $(ENGINE)
	$(BIN)/python -m pytest -q

test-slow: $(ENGINE)
	$(BIN)/python -m pytest -q -m slow

bench: $(ENGINE)
	$(BIN)/python benchmarks/void_throughput.py
	$(BIN)/python benchmarks/spot_throughput.py
	$(BIN)/python benchmarks/analysis_speed.py

clean:
	rm -rf $(VENV) target runs python/siloflow/_engine*.so
