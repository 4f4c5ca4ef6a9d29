# Two commands do everything on a fresh machine with Python 3.11:
#   make run    rehearse the default mission against a sim_link vehicle (logs + report)
#   make test   run the test suite
# and, for developers:
#   make test-fast   the suite without the `slow` marker (no long rehearsal flights)
#   make lint        ruff (format check + lint) and the architecture contracts (import-linter)
#   make format      apply ruff's formatter and safe fixes
#   make bench       every benchmark in bench/ with --quick (one JSON line each, last line)
#   make test-px4    fly the shipped PX4 missions against real PX4 SITL (not part of `make test`:
#                    needs PX4_SITL_BUILD=.../build/px4_sitl_default; FLIGHTS=10 for ten each)
#   make faults      the fault matrix (long profile) against sim_link vehicles: a table of verdicts
#   make test-px4-faults  the fault cases PX4 can show, against real PX4 SITL (PX4_SITL_BUILD)
#   make test-px4-paired  seeded missions flown with minimum jerk and dynamics-aware on PX4 SITL
#                    (SEEDS=101-112, PAIRED=logs/px4_paired, PRESET=px4_sih_identified for the retrained penalty)
#   make px4-results  results/px4_sitl/real_px4.md from the paired flights (PAIRED=folder[,folder2];
#                    COMPARE=folder[,...]: campaigns for the paired tables only)
#   make screenshot  rehearse the default mission and regenerate docs/rerun_view.png (needs Vulkan)
#   make foxglove-layout  regenerate flight_configs/foxglove_layout.json
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
MISSION ?= flight_configs/default.yaml
BENCHES := $(wildcard bench/*.py)
FLIGHTS ?= 1
SEEDS   ?= 101-112
PAIRED  ?= logs/px4_paired
PRESET  ?=
COMPARE ?=
LINT_PATHS := groundstation planner sim_link tests bench
comma := ,

.PHONY: run test test-fast test-px4 test-px4-faults test-px4-paired px4-results faults lint format bench install install-test clean screenshot foxglove-layout

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Re-install only when pyproject.toml changes.
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

install: $(VENV)/.installed
install-test: $(VENV)/.installed-test

run: $(VENV)/.installed
	$(BIN)/groundstation rehearse $(MISSION)

# Three pytest-xdist workers, each module on one worker (--dist loadscope: a module's shared
# flight is flown once). Much of the suite is real-time flights that leave a core idle, so three
# workers on two cores overlap them with the CPU-bound tests (cold cache, 2-core VM: one process
# 1379 s; -n 2 623 s; -n 3 460 s, and 522 s beside a busy process). WORKERS=0: one process.
# --durations: every run says where its time went (issue 15: the suite's time on a fresh machine)
WORKERS ?= 3
XDIST   := $(if $(filter 0,$(WORKERS)),-p no:xdist,-n $(WORKERS) --dist loadscope)
test: $(VENV)/.installed-test
	$(BIN)/python -m pytest -q -p no:cacheprovider $(XDIST) --durations=30 $(PYTEST_ARGS)

test-fast: $(VENV)/.installed-test
	$(BIN)/python -m pytest -q -p no:cacheprovider $(XDIST) -m "not slow" $(PYTEST_ARGS)

test-px4: $(VENV)/.installed-test
	$(BIN)/python tests/px4_missions.py --flights $(FLIGHTS) $(PX4_ARGS)

test-px4-paired: $(VENV)/.installed-test
	$(BIN)/python tests/px4_paired.py --seeds $(SEEDS) --log-root $(PAIRED) $(if $(PRESET),--preset $(PRESET)) $(PX4_ARGS)

px4-results: $(VENV)/.installed-test
	$(BIN)/python tests/px4_results.py $(foreach p,$(subst $(comma), ,$(PAIRED)),--paired $(p)) $(foreach p,$(subst $(comma), ,$(COMPARE)),--compare $(p)) $(PX4_ARGS)

faults: $(VENV)/.installed-test
	$(BIN)/python -m groundstation faults --profile long

test-px4-faults: $(VENV)/.installed-test
	$(BIN)/python tests/px4_faults.py --out logs/px4-faults-$$(date -u +%Y%m%dT%H%M%SZ)

screenshot: $(VENV)/.installed
	rm -rf logs/screenshot
	$(BIN)/groundstation rehearse flight_configs/default.yaml --log-root logs/screenshot --quiet --no-report
	$(BIN)/groundstation review $$(ls -d logs/screenshot/*/ | head -1) --screenshot docs/rerun_view.png

foxglove-layout: $(VENV)/.installed
	$(BIN)/python -m groundstation.recording.foxglove_layout flight_configs/foxglove_layout.json

lint: $(VENV)/.installed-test
	$(BIN)/ruff format --check $(LINT_PATHS)
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/lint-imports

format: $(VENV)/.installed-test
	$(BIN)/ruff format $(LINT_PATHS)
	$(BIN)/ruff check --fix $(LINT_PATHS)

bench: $(VENV)/.installed-test
	@for b in $(BENCHES); do echo "== $$b --quick"; $(BIN)/python $$b --quick || exit $$?; done

clean:
	rm -rf $(VENV)
