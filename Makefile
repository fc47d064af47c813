# The two entry points of README.md: `make run` (the main job) and `make test`.
# Both create the virtual environment on first use, from pyproject.toml alone.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test test-fast regression typecheck venv clean

run: $(STAMP)
	$(BIN)/pipeline run --stage all

# The suite on one pytest-xdist worker per core, then the tests marked alone by themselves
# (pyproject.toml says which and why). Both parts run, and either failing fails the target; they
# share one folder for the run's session data (strain tables, ingested trials).
test: $(STAMP)
	@shared=$$(mktemp -d); trap 'rm -rf "$$shared"' EXIT; status=0; \
	PIPELINE_TEST_SHARED=$$shared $(BIN)/python -m pytest -q -n auto -m "not alone and not regression" || status=1; \
	PIPELINE_TEST_SHARED=$$shared $(BIN)/python -m pytest -q -m "alone and not regression" || status=1; \
	exit $$status

# The quick loop: everything but the tests marked slow or alone, on every core, no browser.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n auto -m "not slow and not alone and not regression"

# The whole-dataset regression against the published values (CI runs it after make test): on
# every core, then its tests marked alone by themselves, as make test does.
regression: $(STAMP)
	@status=0; \
	$(BIN)/python -m pytest -q -n auto -m "regression and not alone" || status=1; \
	$(BIN)/python -m pytest -q -m "regression and alone" || status=1; \
	exit $$status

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
