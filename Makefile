# Quick start: `make run` then `make test`. The environment is created on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test test-slow bench lint validate clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/railopt blind-test

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

# the end-to-end checks that take minutes each (CI runs them after `make test`)
test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

bench: $(STAMP)
	$(PY) scripts/bench.py --out bench/results.json

validate: $(STAMP)
	$(PY) scripts/validate.py

lint: $(STAMP)
	$(VENV)/bin/ruff check railopt tests scripts

clean:
	rm -rf $(VENV) build *.egg-info
