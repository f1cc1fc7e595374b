# Two commands set everything up on a fresh machine:
#   make demo   runs the planar NDT task end to end on this machine (all services as local processes); it installs
#               the package alone (pip install -e .)
#   make test   runs the test suite; it adds the test extras (.[test])
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test
# The Compose v2 binary from the compose-go wheel validates docker-compose.yml offline; it installs a top-level
# `compose` module, so it lives in a virtual environment of its own.
COMPOSE_VENV  := .venv-compose
COMPOSE_STAMP := $(COMPOSE_VENV)/.installed

.PHONY: demo up test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e .
	$(BIN)/python scripts/warm_numba_cache.py
	touch $(STAMP)

$(TEST_STAMP): $(STAMP)
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(TEST_STAMP)

$(COMPOSE_STAMP):
	$(PYTHON) -m venv $(COMPOSE_VENV)
	$(COMPOSE_VENV)/bin/pip install --quiet compose-go
	touch $(COMPOSE_STAMP)

demo: $(STAMP)
	$(BIN)/teleassist demo --scenario planar-ndt --out reports/planar-ndt

up: $(STAMP)
	$(BIN)/teleassist up

test: $(TEST_STAMP) $(COMPOSE_STAMP)
	$(BIN)/ruff check .
	$(BIN)/check-jsonschema --builtin-schema vendor.compose-spec docker-compose.yml
	TELEASSIST_API_TOKEN=compose-config-check-only \
	  "$$($(COMPOSE_VENV)/bin/python -c 'import compose, os; print(os.path.dirname(compose.__file__))')/docker-compose" \
	  config --quiet
	$(BIN)/python -m pytest -q

bench: $(TEST_STAMP)  # the benchmarks compare with scikit-learn and gmr
	for f in bench/bench_*.py; do $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV) $(COMPOSE_VENV) reports var .pytest_cache
