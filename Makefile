VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python
CHROMIUM := /usr/bin/chromium

.PHONY: run test bench lint clean chromium redis screenshots

$(STAMP): pyproject.toml
	@py=""; \
	for cand in python3.11 python3; do \
		if command -v $$cand >/dev/null 2>&1 && \
		   $$cand -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' >/dev/null 2>&1; then \
			py=$$cand; break; \
		fi; \
	done; \
	if [ -z "$$py" ]; then \
		echo "error: Python >= 3.11 is required to create $(VENV) (tried python3.11, python3)" >&2; \
		exit 1; \
	fi; \
	echo "Creating $(VENV) with $$py"; \
	$$py -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[test]'
	touch $@

run: $(STAMP)
	$(VENV)/bin/carillon serve

# The Redis tests (issue 17: rooms shared by several server processes) start Debian's
# redis-server on a loopback port of their own: installed the same way. `make run` needs none.
REDIS := /usr/bin/redis-server

redis:
	@if [ -x $(REDIS) ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "Installing Debian's redis-server for the tests of rooms shared through Redis"; \
		export DEBIAN_FRONTEND=noninteractive; \
		apt-get update -qq && apt-get install -y -qq redis-server; \
	else \
		echo "error: the tests need Debian's redis-server at $(REDIS);" \
		     "install it as root: apt-get install redis-server" >&2; \
		exit 1; \
	fi

# The browser tests drive Debian's chromium (never a downloaded build): installed with apt-get
# when missing and running as root, else a clear message of what to install.
chromium:
	@if [ -x $(CHROMIUM) ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "Installing Debian's chromium for the browser tests"; \
		export DEBIAN_FRONTEND=noninteractive; \
		apt-get update -qq && apt-get install -y -qq chromium fonts-liberation fonts-dejavu-core; \
	else \
		echo "error: the browser tests need Debian's chromium at $(CHROMIUM);" \
		     "install it as root: apt-get install chromium fonts-liberation" >&2; \
		exit 1; \
	fi

# Two workers (one per core of this machine: three were no faster, measured in docs/benchmarks.md;
# `make test WORKERS=1` for one), each test file on one
# worker so that a module's server starts once. The tests wait for events, never for durations,
# so they hold on a busy machine and beside another run.
WORKERS ?= 2

test: $(STAMP) chromium redis
	$(PY) -m pytest -q -n $(WORKERS) --dist loadfile
	NUMBA_DISABLE_JIT=1 $(PY) -m pytest -q -n $(WORKERS) -m nojit_ok tests/dynamics

bench: $(STAMP) chromium
	$(VENV)/bin/carillon bench dynamics
	$(VENV)/bin/carillon bench loop
	$(VENV)/bin/carillon bench fanout
	$(VENV)/bin/carillon bench sound

screenshots: $(STAMP) chromium
	$(VENV)/bin/carillon screenshots

LINTED := dynamics hw_bridge server profiles tests

lint: $(STAMP)
	$(VENV)/bin/ruff format --check $(LINTED)
	$(VENV)/bin/ruff check $(LINTED)
	$(VENV)/bin/mypy $(LINTED)

clean:
	rm -rf $(VENV) build data *.egg-info
