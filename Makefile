# stemmap — the two commands a user needs are `make demo` and `make test`;
# both create .venv/ and install stemmap (with its dev extra) first when needed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-fast bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: install
	$(BIN)/stemmap demo -o demo_out --force

test: install
	$(BIN)/python -m pytest -n 2 tests

test-fast: install
	$(BIN)/python -m pytest -n 2 -m "not slow" tests

bench: install
	$(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache
