# Two commands set everything up on a fresh machine (Debian with python3):
#   make demo   create .venv if missing, install hydrapos, run the main job
#   make test   create .venv with the test extras if missing, run the test suite
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python

.PHONY: demo test clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(VENV)/.installed: pyproject.toml | $(PY)
	$(PY) -m pip install -q -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(PY)
	$(PY) -m pip install -q -e '.[test]'
	touch $@ $(VENV)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/hydrapos demo

# two workers (pytest-xdist), each test file on one of them so that its fixtures are made once
test: $(VENV)/.installed-test
	$(PY) -m pytest -q -n 2 --dist loadfile

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache .hypothesis .numba-cache
