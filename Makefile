# The README's two commands: `make serve` and `make test`. Everything is set up from nothing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
WEB_STAMP := web/node_modules/.installed

.PHONY: test test-slow lint audit fuzz bench serve clean

$(STAMP): pyproject.toml client/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ./client -e '.[server,trainer,dev]'
	touch $(STAMP)

$(WEB_STAMP): web/package.json web/package-lock.json
	cd web && npm ci --no-audit --no-fund --loglevel=error
	touch $(WEB_STAMP)

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy
	$(PY) -m bandit -q -r core client/mimicgrasp server trainer bench

# Known vulnerabilities in the installed dependencies (needs PyPI's JSON API or OSV).
audit: $(STAMP)
	$(VENV)/bin/pip-audit --progress-spinner off --strict

# The long schemathesis run against a live server (CI runs a bounded one in the tests).
fuzz: $(STAMP)
	$(PY) bench/fuzz.py --max-examples 300

# Every benchmark figure in one run (minutes; not part of the tests).
bench: $(STAMP)
	$(PY) -m pip install --quiet -e '.[bench]'
	$(PY) bench/all.py

test: lint $(WEB_STAMP)
	$(PY) -m pytest -n 2

test-slow: $(STAMP)
	$(PY) -m pytest -n 2 -m slow

serve: $(STAMP)
	$(VENV)/bin/mimicgrasp-server --host 127.0.0.1 --port 8000 --policies policies

clean:
	rm -rf $(VENV) web/node_modules .mypy_cache .ruff_cache .pytest_cache
