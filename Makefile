# bayescal: `make demo` and `make test` work on a fresh machine.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
# First Python >= 3.12 found on PATH.
PYTHON ?= $(shell for p in python3.12 python3.13 python3.14 python3; do \
  if command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; then command -v $$p; break; fi; done)

.PHONY: demo test test-slow test-all venv data bench bench-quick notebooks clean

$(VENV)/.installed: pyproject.toml
	@if [ -z "$(PYTHON)" ]; then echo "error: bayescal needs Python >= 3.12 (arviz 1.x); none found on PATH. Install one (e.g. 'pyenv install 3.12') and retry." >&2; exit 1; fi
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,fleet]'
	touch $@

venv: $(VENV)/.installed

demo: venv
	$(VENV)/bin/bayescal fit data/mpu9265_accel_full.csv --out /tmp/bayescal-demo-cal.json
	@echo
	@echo "The calibration is in /tmp/bayescal-demo-cal.json. bayescal is installed in $(VENV):"
	@echo "  run $(VENV)/bin/bayescal --help, or 'source $(VENV)/bin/activate' and then bayescal --help;"
	@echo "  'pip install .' (or 'pipx install .') installs the bayescal command for your user."

test: venv
	$(PY) -m pytest -n 2 -m "not slow" tests

test-slow: venv
	$(PY) -m pytest -n 2 -m slow tests

test-all: venv
	$(PY) -m pytest -n 2 tests

data: venv
	$(PY) data/make_sessions.py

bench: venv
	$(PY) -m benchmarks.run

bench-quick: venv
	$(PY) -m benchmarks.run --quick

notebooks: venv
	$(PY) -m jupyter nbconvert --to notebook --execute --inplace notebooks/*.ipynb

clean:
	rm -rf $(VENV)
