# Two set-up commands for a fresh machine: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test install bench clean lock

$(BIN)/python:
	$(PY) -m venv $(VENV)

# Exact versions from requirements.lock, then the package itself without touching them.
$(STAMP): pyproject.toml requirements.lock | $(BIN)/python
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements.lock
	$(BIN)/pip install --quiet --no-deps -e .
	$(BIN)/rerun analytics disable > /dev/null 2>&1 || true  # no usage data from the Rerun CLI
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/darc up --scenario A --method PO-HU --steps 500

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/darc bench planner --json

# Regenerate requirements.lock from pyproject.toml's bounded ranges (pip-tools, in a scratch venv).
lock:
	rm -rf .lockvenv && $(PY) -m venv .lockvenv && .lockvenv/bin/pip install --quiet pip-tools
	.lockvenv/bin/pip-compile --quiet --extra test --strip-extras --no-emit-index-url --no-emit-find-links \
		-o requirements.lock pyproject.toml
	rm -rf .lockvenv

clean:
	rm -rf $(VENV)
