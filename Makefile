# The two entry points of README.md: `make run` (the main job) and `make test`.
# Both create the virtual environment on first use, from pyproject.toml alone.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test test-fast typecheck venv clean

run: $(STAMP)
	$(BIN)/pipeline run --stage all

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The quick loop: everything but the tests marked slow (pyproject.toml), no browser.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

# The type checker CI runs (configured in pyproject.toml: pipeline/, stages/, schemas/).
typecheck: $(STAMP)
	$(BIN)/mypy

venv: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; v = sys.version_info[:2]; sys.exit(0 if v == (3, 11) else f"Python 3.11 is required, {sys.executable} is {v[0]}.{v[1]}")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $@

clean:
	rm -rf $(VENV) *.egg-info
