VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python

.PHONY: run test bench lint clean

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

test: $(STAMP)
	$(PY) -m pytest -q
	NUMBA_DISABLE_JIT=1 $(PY) -m pytest -q -m nojit_ok tests/dynamics

bench: $(STAMP)
	$(VENV)/bin/carillon bench dynamics
	$(VENV)/bin/carillon bench loop
	$(VENV)/bin/carillon bench fanout

lint: $(STAMP)
	$(VENV)/bin/ruff check dynamics hw_bridge server
	$(VENV)/bin/mypy dynamics hw_bridge server

clean:
	rm -rf $(VENV) build data *.egg-info
