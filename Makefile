# Two commands on a fresh machine with Python 3.10 or newer:
#   make reproduce   set up .venv (created if missing, the package installed with its test
#                    tools) and run `biglide reproduce` on the built-in parameters
#   make test        the same set-up step (a no-op once done), then the test suite
# The install is redone only when pyproject.toml is newer than the stamp in the venv.
# Variables: PYTHON (the interpreter that creates the venv), VENV (its directory; CI uses
# its own), REPRODUCE_ARGS and PYTEST_ARGS (passed on), e.g.
#   make test PYTEST_ARGS="-k cli -n0"

PYTHON ?= python3
VENV ?= .venv
REPRODUCE_ARGS ?=
PYTEST_ARGS ?=

STAMP := $(VENV)/.installed

.PHONY: setup reproduce test

setup: $(STAMP)

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

# Order-only on the interpreter: creating the venv must not count as a newer prerequisite.
# pip is upgraded first because the one bundled with early Python 3.10 releases cannot make
# an editable install from pyproject.toml alone.
$(STAMP): pyproject.toml | $(VENV)/bin/python
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e ".[dev]"
	touch $@

reproduce: $(STAMP)
	$(VENV)/bin/biglide reproduce $(REPRODUCE_ARGS)

# pytest's exit 5 (no test collected) fails the target like any other non-zero exit; the
# message says why, since make itself only reports the code.
test: $(STAMP)
	@$(VENV)/bin/python -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: that is a failure here" >&2; fi; \
	exit $$rc
