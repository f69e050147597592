# Two set-up commands for a fresh machine: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test install bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	$(BIN)/rerun analytics disable > /dev/null 2>&1 || true  # no usage data from the Rerun CLI
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/darc up --scenario A --method PO-HU --steps 500

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/darc bench planner --json

clean:
	rm -rf $(VENV)
