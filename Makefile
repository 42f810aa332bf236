# Two commands do everything on a fresh machine (Python >= 3.11 with venv):
#   make demo   the Ch. 13 Case I hybrid test, each service its own process over Zenoh on
#               this host (about 2.5 minutes of real time), ending with its report
#   make test   lint, type check and the test suite
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo demo-mil test bench docs clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# setuptools says "Editable installation" for every package-dir layout like ours (rthm in
	# shared/): information only, silenced so that the first make prints only what matters
	PYTHONWARNINGS="ignore:Editable installation" $(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

demo: $(BIN)/.installed
	$(BIN)/rthm launch deploy/local.toml --case hybrid_case1 --duration 120 --out runs/hybrid_case1 \
	  --replace

demo-mil: $(BIN)/.installed
	$(BIN)/rthm run hybrid_case1 --out runs/hybrid_case1_mil --replace

# The multi-process tests (marker zenoh) run on wall-clock time: they run after the CPU-bound
# rest, three at a time where SCHED_FIFO is granted (a launch's loop takes about a fifth of the
# two cores and runs at real-time priority; tests that share one run or judge the loop's
# quality stay together: xdist_group), else one at a time; the launches over the emulator's
# pseudo-terminals (marker pty) then run two at a time, and those whose bounds are on timing
# or that judge a launch over the pseudo-terminals by its motion (marker alone) and the
# console's browser tests last, one at a time.
test: $(BIN)/.installed
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/python -m pytest -q -n 2 -m "not zenoh and not bench" --durations=10; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: treating as a failure"; exit 1; fi; \
	[ $$rc -eq 0 ] || exit $$rc; \
	n=$$($(BIN)/python -c "from rthm.tools.bench_latency import fifo_allowed; \
	  print(3 if fifo_allowed(45) else 1)"); \
	$(BIN)/python -m pytest -q -n $$n -m "zenoh and not pty and not alone and not bench" \
	  --durations=20; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no zenoh tests: treating as a failure"; exit 1; fi; \
	[ $$rc -eq 0 ] || exit $$rc; \
	$(BIN)/python -m pytest -q -n $$(( n > 1 ? 2 : 1 )) -m "zenoh and pty and not alone and not bench" \
	  --durations=10; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no pty tests: treating as a failure"; exit 1; fi; \
	[ $$rc -eq 0 ] || exit $$rc; \
	$(BIN)/python -m pytest -q -m "zenoh and alone and not bench" --durations=10; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no timing tests: treating as a failure"; exit 1; fi; \
	exit $$rc

# the wall-clock benchmarks: the MIL runner's speed, the injected-delay figures across
# separate distributed runs and the actuator-delay estimate against the emulator's truth at
# each baud rate and dead time, and the console's cost to the loop, with their targets
# (about 12 minutes)
bench: $(BIN)/.installed
	$(BIN)/rthm bench mil
	$(BIN)/python -m pytest -q -s -m bench tests/test_delay_injection.py \
	  tests/test_actuator_delay.py tests/test_console.py; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no bench tests: treating as a failure"; exit 1; fi; \
	exit $$rc

docs: $(BIN)/.installed
	$(BIN)/rthm config docs --write docs/configuration.md
	$(BIN)/rthm messages docs --write docs/messages.md

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
