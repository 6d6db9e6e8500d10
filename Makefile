# Quick start: `make demo` and `make test`; each sets up its own virtual environment.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,plant]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/toothscan demo -o demo-out

# TOOTHSCAN_REQUIRE_PG=1: the PostgreSQL tests fail, never skip, where no server can start.
test: $(STAMP)
	$(BIN)/ruff check .
	TOOTHSCAN_REQUIRE_PG=1 $(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) demo-out build *.egg-info
