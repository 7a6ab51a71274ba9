# Two set-up commands (see README): `make sim` runs the main job, `make test` runs the tests.
# Each creates .venv when missing.
# Python 3.11 or newer: prefer an explicit python3.11 when the default python3 is older.
PY ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: sim test bench lint experiment venv clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

sim: $(STAMP)
	$(BIN)/amrd sim --goal 3.8 2.8

# pytest exits 5 when it collected no test: a failure too, said as such (make itself exits 2 on
# any failed recipe, so a caller cannot tell the codes apart).
# Two workers (pytest-xdist): most of the suite is real-time simulation that leaves a core idle;
# on this 2-core machine 7 min 30 s against 12 min 41 s with one (TEST_WORKERS=0: one process).
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS)); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: no tests were collected: failing" >&2; fi; exit $$rc

bench: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[test,bench]'
	$(BIN)/python -m bench

# ruff (pyflakes, pycodestyle, isort, bugbear, pyupgrade, async rules) on the tree, mypy on amrd/
lint: $(STAMP)
	$(BIN)/python -m pip install -q -e '.[test,lint]'
	$(BIN)/ruff check amrd tests bench
	$(BIN)/mypy

# The seed's final test (chapter 6) for T = 0.15, 0.25, 0.35, 0.45 m: report in ./experiment
experiment: $(STAMP)
	$(BIN)/amrd experiment --out experiment

clean:
	rm -rf $(VENV) .pytest_cache
