# Every user-facing target creates or refreshes .venv by itself (idempotent: the stamp
# is newer than pyproject.toml when nothing changed, so a second run costs nothing).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.tagvio-installed
PYTEST_ARGS ?=

.PHONY: demo test bench lint typecheck clean venv

venv: $(STAMP)

# (setup.py and the .pyx: pip compiles the Cython kernel, so an edit there needs a new install)
$(STAMP): pyproject.toml setup.py $(wildcard tagvio/*.pyx)
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	@$(BIN)/python -m pip install -q --disable-pip-version-check --upgrade pip
	@$(BIN)/python -m pip install -q --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check tagvio services apps tests bench
	$(BIN)/ruff format --check tagvio services apps tests bench

typecheck: $(STAMP)
	$(BIN)/mypy

test: $(STAMP) lint typecheck
	$(BIN)/python -m pytest $(PYTEST_ARGS)

demo: $(STAMP)
	$(BIN)/tagvio demo

bench: $(STAMP)
	$(BIN)/python -m bench

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache build *.egg-info tagvio/*.c tagvio/*.so
