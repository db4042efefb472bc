# Every target creates .venv and installs the project first, so a fresh machine needs nothing else.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow test-loaded bench fuzz figures clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/stmpc demo --policy tube

# two workers, one per core; each test file runs whole on one worker (its fixtures once)
PYTEST := $(BIN)/python -m pytest -q -n 2 --dist loadfile

test: $(STAMP)
	$(PYTEST)

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

# the suite as a busy CI machine runs it: four busy loops (tests/stress.py) beside it
test-loaded: $(STAMP)
	$(BIN)/python tests/stress.py --loops 4 -- $(PYTEST)

figures: $(STAMP)
	$(BIN)/stmpc figures --scenario seed --out docs/figures

fuzz: $(STAMP)
	$(BIN)/stmpc fuzz --count 100000 --json

clean:
	rm -rf $(VENV) build *.egg-info
