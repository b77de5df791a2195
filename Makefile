# trackqa: the two commands in the README (`make run`, `make test`) do all set-up themselves.
# Every environment installs exactly what uv.lock lists; uv itself comes from the hashes in
# tools/uv-requirements.txt.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TOOLS := .venv-tools
UV := $(TOOLS)/bin/uv
STAMP := $(VENV)/.synced
CHROMIUM ?= /usr/bin/chromium

# uv installs into .venv with the interpreter found as $(PYTHON), never a downloaded one.
export UV_PROJECT_ENVIRONMENT := $(abspath $(VENV))
export UV_PYTHON := $(shell command -v $(PYTHON))
export UV_PYTHON_DOWNLOADS := never
# The packaging test builds the wheel with the same uv.
export TRACKQA_UV := $(abspath $(UV))

.PHONY: run test test-lowest lint format bench lock upgrade wheel chromium postgres-tools clean

$(UV): tools/uv-requirements.txt
	$(PYTHON) -m venv $(TOOLS)
	$(TOOLS)/bin/pip install --quiet --require-hashes --no-deps -r tools/uv-requirements.txt
	touch $(UV)

# --locked: refuse a lock that no longer matches pyproject.toml, instead of re-resolving.
$(STAMP): uv.lock pyproject.toml | $(UV)
	$(UV) sync --locked --quiet
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/trackqa serve --demo

# lint-imports: the layer table of docs/architecture.md and "no import circles" ([tool.importlinter]).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports --no-logo

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# Re-resolve uv.lock from pyproject.toml, keeping every locked version that still fits.
lock: | $(UV)
	$(UV) lock
	@echo "uv.lock re-resolved; commit it with the pyproject.toml change that needed it."

# Re-resolve every package to its newest allowed version, then run the whole suite on it.
upgrade: | $(UV)
	$(UV) lock --upgrade
	$(MAKE) test

# A release in dist/: the wheel, the sdist, and the locked runtime requirements with hashes.
wheel: | $(UV)
	$(UV) build --quiet --out-dir dist
	$(UV) export --frozen --no-dev --no-emit-project --quiet --output-file dist/requirements.txt

# Browser tests need the system Chromium; install it when we can, refuse loudly when we cannot.
chromium:
	@if [ -x "$(CHROMIUM)" ]; then exit 0; fi; \
	if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
		echo "Installing Debian's chromium for the browser tests..."; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	fi; \
	if [ ! -x "$(CHROMIUM)" ]; then \
		echo "error: $(CHROMIUM) is missing. Install Debian's 'chromium' package (as root: apt-get install chromium)."; \
		exit 1; \
	fi

# The PostgreSQL tests start a throwaway server with initdb/pg_ctl; install them when missing.
postgres-tools:
	@if command -v pg_ctl >/dev/null || ls /usr/lib/postgresql/*/bin/pg_ctl >/dev/null 2>&1; then exit 0; fi; \
	if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
		echo "Installing PostgreSQL server binaries for the tests..."; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null; \
	fi; \
	if ! command -v pg_ctl >/dev/null && ! ls /usr/lib/postgresql/*/bin/pg_ctl >/dev/null 2>&1; then \
		echo "error: PostgreSQL server binaries (initdb, pg_ctl) are missing. Install Debian's 'postgresql'."; \
		exit 1; \
	fi

test: $(STAMP) chromium postgres-tools lint
	$(BIN)/python -m pytest

# The lowest versions pyproject.toml allows, resolved afresh into a venv of their own: a check
# that the lower bounds are true (not run in CI: it takes as long as `make test`).
LOWEST := .venv-lowest
test-lowest: chromium postgres-tools | $(UV)
	$(UV) venv --quiet --allow-existing $(LOWEST)
	$(UV) pip compile pyproject.toml --group dev --resolution lowest-direct --quiet \
		--python $(LOWEST)/bin/python -o $(LOWEST)/requirements.txt
	$(UV) pip install --quiet --python $(LOWEST)/bin/python -r $(LOWEST)/requirements.txt
	$(UV) pip install --quiet --python $(LOWEST)/bin/python --no-deps -e .
	$(LOWEST)/bin/python -m pytest

bench: $(STAMP)
	$(BIN)/python -m bench

clean:
	rm -rf $(VENV) $(TOOLS) $(LOWEST) .pytest_cache .ruff_cache .mypy_cache .import_linter_cache .hypothesis build dist
