# The README's two commands: `make serve` and `make test`. Everything is set up from nothing.
PYTHON ?= python3
HOST ?= 127.0.0.1
PORT ?= 8000
# The test environment: the server, the trainer (torch), the SDK and the dev tools.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# The serving environment: only what `pip install '.[server]'` brings (no torch, no dev tools).
SERVE_VENV := .venv-serve
SERVE_STAMP := $(SERVE_VENV)/.installed
WEB_STAMP := web/node_modules/.installed
# Blender as the bpy module, for tests/test_blender.py: its own venv, as bpy pins numpy < 2.
BLENDER_VENV := .venv-blender
BLENDER_STAMP := $(BLENDER_VENV)/.installed
# The viewer's bundle, built from web/src (tests/test_viewer.py checks the committed copy).
BUNDLE ?= server/mimicgrasp/server/static/viewer.js
# Debian packages the tests drive for real: the browser (tests/test_viewer.py), the proxy
# (tests/test_deploy.py), Node for web/ and, while setup.py builds a C extension, a compiler.

.PHONY: test test-slow lint audit fuzz bench serve bundle runs system-deps clean

$(STAMP): pyproject.toml client/pyproject.toml $(wildcard setup.py)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ./client -e '.[server,trainer,dev]'
	touch $(STAMP)

$(SERVE_STAMP): pyproject.toml $(wildcard setup.py)
	$(PYTHON) -m venv $(SERVE_VENV)
	$(SERVE_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(SERVE_VENV)/bin/python -m pip install --quiet -e '.[server]'
	touch $(SERVE_STAMP)

$(WEB_STAMP): web/package.json web/package-lock.json
	cd web && npm ci --no-audit --no-fund --loglevel=error
	touch $(WEB_STAMP)

$(BLENDER_STAMP):
	$(PYTHON) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/python -m pip install --quiet bpy==5.0.1
	touch $(BLENDER_STAMP)

# Installs what is missing with apt-get when run as root; otherwise says what to install.
system-deps:
	@missing=""; \
	command -v chromium >/dev/null 2>&1 || missing="$$missing chromium"; \
	{ command -v nginx >/dev/null 2>&1 || [ -x /usr/sbin/nginx ]; } || missing="$$missing nginx"; \
	command -v npm >/dev/null 2>&1 || missing="$$missing nodejs npm"; \
	[ ! -f setup.py ] || command -v cc >/dev/null 2>&1 || missing="$$missing gcc libc6-dev"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u 2>/dev/null)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing$$missing (apt-get)"; \
	    export DEBIAN_FRONTEND=noninteractive; \
	    apt-get update -qq && apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	  else \
	    echo "make test needs the Debian packages:$$missing (the tests run them)." >&2; \
	    echo "Install them with: sudo apt-get install$$missing   (or run make test as root)" >&2; \
	    exit 1; \
	  fi; \
	fi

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

# Every benchmark figure in one run (minutes; not part of the tests); writes docs/BENCH.md.
bench: $(STAMP)
	$(PY) -m pip install --quiet -e '.[bench]'
	$(PY) bench/all.py --out docs/BENCH.md

# The table of every training run, from the logs in reports/logs (tests check it is current).
runs: $(STAMP)
	$(VENV)/bin/mimicgrasp-eval --runs reports/logs --out docs

# The viewer's bundle from web/src (deterministic: the same source gives the same bytes).
bundle: $(WEB_STAMP)
	cd web && node_modules/.bin/esbuild src/viewer.js --bundle --minify --format=esm --target=es2020 \
	  --legal-comments=none --log-level=warning --outfile=$(abspath $(BUNDLE))

test: system-deps lint $(WEB_STAMP) $(BLENDER_STAMP)
	$(PY) -m pytest -n 2

test-slow: $(STAMP)
	$(PY) -m pytest -n 2 -m slow

serve: $(SERVE_STAMP)
	@echo "viewer: http://$(HOST):$(PORT)/   API docs: http://$(HOST):$(PORT)/docs"
	$(SERVE_VENV)/bin/mimicgrasp-server --host $(HOST) --port $(PORT) --policies policies

clean:
	rm -rf $(VENV) $(SERVE_VENV) $(BLENDER_VENV) web/node_modules .mypy_cache .ruff_cache .pytest_cache
