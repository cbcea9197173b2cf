# Two entry points for a fresh machine: `make run` (the main job) and `make test` (the tests).
# Each creates .venv/ at the repository root if it is missing and installs what it needs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml constraints.txt | cksum | cut -d' ' -f1)

.PHONY: run test lint bench venv clean constraints

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip

$(STAMP): $(PY) pyproject.toml constraints.txt
	$(PY) -m pip install -c constraints.txt -e '.[ros,test]'
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/bsr-launch sim --trajectory pool_square --controller improved

test: $(STAMP)
	$(VENV)/bin/ruff check src test bench launch
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) bench/mpc_step.py
	$(PY) bench/graph.py

clean:
	rm -rf $(VENV)

# after a deliberate upgrade (pip install -U ... in .venv, tests green): pin what is installed
constraints: $(STAMP)
	{ sed -n '1,2p' constraints.txt; $(PY) -m pip freeze --exclude-editable | grep -v '^#'; } \
		> constraints.txt.new && mv constraints.txt.new constraints.txt
