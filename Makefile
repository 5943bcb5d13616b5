# Two commands for a fresh machine: `make demo` and `make test`. Each builds .venv first: pip
# without byte-compiling all the dependencies, then only the modules the project imports
# (efficientfuser/warm_bytecode.py).
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
# the cluster extra (Ray): the tests need it, the demo does not
CLUSTER := $(VENV)/.cluster

.PHONY: venv lint test test-fast demo profile bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet --no-compile -e '.[test]'
	$(VENV)/bin/python -m efficientfuser.warm_bytecode
	touch $(STAMP)

$(CLUSTER): $(STAMP)
	$(VENV)/bin/pip install --quiet --no-compile -e '.[test,cluster]'
	touch $(CLUSTER)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint $(CLUSTER)
	$(VENV)/bin/python -m pytest -q

test-fast: $(CLUSTER)
	$(VENV)/bin/python -m pytest -q -m "not slow"

demo: $(STAMP)
	$(VENV)/bin/efficientfuser demo

profile: $(STAMP)
	$(VENV)/bin/efficientfuser profile --all

bench: $(STAMP)
	$(VENV)/bin/efficientfuser bench

clean:
	rm -rf $(VENV) outputs runs
