# stemmap — the two commands a user needs are `make demo` and `make test`;
# both create .venv/ and install stemmap (with its dev extra) first when needed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install browser demo test test-fast bench clean
# root installs the browser test's Debian packages itself; anyone else through sudo (no prompt)
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo -n)

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: install
	$(BIN)/stemmap demo -o demo_out --force

# the report's browser test drives Debian's headless Chromium through chromedriver
browser:
	@command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1 || \
	  ( $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq \
	    --no-install-recommends chromium chromium-driver >/dev/null ) || \
	  echo "warning: could not install chromium and chromium-driver: the browser test will be skipped"

test: install browser
	$(BIN)/python -m pytest -n 2 tests

test-fast: install
	$(BIN)/python -m pytest -n 2 -m "not slow" tests

bench: install
	$(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache
