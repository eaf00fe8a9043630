# dfls_ros: one-command set-up. `make bench` runs the emulated bench, `make test` lints + tests
# (`make test-fast`: unit tests only, markers in pyproject.toml).
# Both create .venv when missing and reinstall only when the requirements or build files change
# (a stamp .venv/.installed-<hash> records what was installed).

PYTHON ?= python3.11
PIP_VERSION ?= 26.3
VENV ?= .venv
ARGS ?=

BIN := $(VENV)/bin
INSTALL_INPUTS := requirements.txt setup.py setup.cfg package.xml
INSTALL_HASH := $(shell cat $(INSTALL_INPUTS) 2>/dev/null | sha256sum | cut -c1-16)
STAMP := $(VENV)/.installed-$(INSTALL_HASH)
BENCH_HASH := $(shell cat requirements-bench.txt 2>/dev/null | sha256sum | cut -c1-16)
BENCH_STAMP := $(VENV)/.installed-bench-$(BENCH_HASH)

.PHONY: bench test test-fast install bench-deps benchmarks

bench: $(STAMP)
	$(BIN)/dfls-bench $(ARGS)

# Every test at once on TEST_WORKERS pytest-xdist workers, a module per worker at a time
# (test/conftest.py: long modules first). More workers than cores: most integration
# tests wait on a graph; `realtime` tests take turns, at SCHED_RR where permitted
# (test/realtime_lane.py).
TEST_WORKERS ?= 4

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile test

# The edit-test loop: lint + unit tests only (no child processes, no DDS, nothing slow), < 1 min.
test-fast: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2 --dist loadfile -m "not integration and not slow" test

install: $(STAMP)

# Serialised with flock: several people may run make in this tree at once.
$(STAMP):
	@mkdir -p $(VENV)
	@flock $(VENV)/.install.lock sh -ec '\
	  if [ -e "$(STAMP)" ]; then exit 0; fi; \
	  if [ ! -x "$(BIN)/python" ]; then \
	    echo "creating $(VENV) with $(PYTHON)"; \
	    $(PYTHON) -m venv $(VENV); \
	    $(BIN)/python -m pip install -q pip==$(PIP_VERSION); \
	  fi; \
	  touch $(VENV)/COLCON_IGNORE; \
	  echo "installing requirements.txt and dfls_ros (editable) into $(VENV)"; \
	  $(BIN)/python -m pip install -q -r requirements.txt; \
	  $(BIN)/python -m pip install -q --no-build-isolation --no-deps -e .; \
	  find $(VENV) -maxdepth 1 -name ".installed-*" ! -name ".installed-bench-*" -delete; \
	  touch "$(STAMP)"'

bench-deps: $(BENCH_STAMP)

$(BENCH_STAMP): $(STAMP)
	@flock $(VENV)/.install.lock sh -ec '\
	  if [ -e "$(BENCH_STAMP)" ]; then exit 0; fi; \
	  $(BIN)/python -m pip install -q -r requirements-bench.txt; \
	  rm -f $(VENV)/.installed-bench-*; \
	  touch "$(BENCH_STAMP)"'

benchmarks: $(STAMP)
	@set -e; found=0; \
	for f in benchmarks/*_bench.py; do \
	  [ -e "$$f" ] || continue; found=1; \
	  echo "== $$f"; $(BIN)/python "$$f"; \
	done; \
	[ $$found = 1 ] || echo "no benchmarks/*_bench.py yet"
