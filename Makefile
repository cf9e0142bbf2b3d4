# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_out

.PHONY: demo test lint bench bench-peers sysdeps venv samples golden mutate clean

# open3d needs the system library libusb-1.0 (Debian package libusb-1.0-0).
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing libusb-1.0-0 (needed by open3d) with apt-get" >&2; \
	    (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 || \
	     (apt-get update -qq >/dev/null && apt-get install -y -qq libusb-1.0-0 >/dev/null)) || \
	     { echo "error: apt-get could not install libusb-1.0-0; install it and rerun" >&2; exit 1; }; \
	  else \
	    echo "error: open3d needs libusb-1.0; install it (Debian/Ubuntu: sudo apt-get install libusb-1.0-0) and rerun" >&2; exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[test,bench]'
	@touch $(STAMP)

venv: sysdeps $(STAMP)

demo: venv
	@bash samples/demo.sh $(BIN)/loctool $(DEMO_OUT)

# the house rules first (seconds), then the suite, on TEST_JOBS processes (pytest-xdist)
TEST_JOBS ?= 2
test: venv lint
	$(BIN)/python -m pytest -q -p no:cacheprovider -n $(TEST_JOBS) tests

lint: venv
	$(BIN)/ruff check .
	BIN=$(BIN) tools/typecheck.sh

# Peers that pin versions loctool does not get their own environment (benchmarks only).
PEER_VENV := .venv-kiss-slam
$(PEER_VENV)/.installed:
	@test -x $(PEER_VENV)/bin/python || $(PYTHON) -m venv $(PEER_VENV)
	$(PEER_VENV)/bin/python -m pip install -q kiss-slam==0.0.2 pillow
	@touch $@

bench-peers: $(PEER_VENV)/.installed

bench: venv bench-peers
	@for b in benchmarks/[!_]*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

# Every stage's run folder on the bundled samples against tests/golden/golden.json (byte for
# byte but for timing fields): how a refactoring shows it changed nothing. UPDATE=1 rewrites.
golden: venv
	$(BIN)/python tests/golden/run_golden.py $(if $(UPDATE),--update)

# Mutation testing of the formula modules, each against its own fast tests (slow: not in CI).
# MODULE=ekf (or several, space-separated) for some; SURVIVORS=1 tests only the last run's
# live mutants again, with the tests as they are now. The README has the figures.
MUTATE_STAMP := $(VENV)/.installed-mutate
$(MUTATE_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[test,bench,mutate]'
	@touch $@

mutate: venv $(MUTATE_STAMP)
	@# LOCTOOL_DATA (relative to the repository, as .ci/run sets it) runs the data tests too
	$(BIN)/python tools/mutate.py $(MODULE) $(if $(SURVIVORS),--survivors)

# Regenerates the bundled sample logs (committed; see samples/README.md).
samples: venv
	@bash samples/regenerate.sh $(BIN)/loctool

clean:
	rm -rf $(VENV) $(PEER_VENV) $(DEMO_OUT) build *.egg-info
