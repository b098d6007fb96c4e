# The two commands (README): `make run` and `make test`. Each sets itself up first.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
SCENARIO ?= scenarios/paper_simulink.yaml
MODE     ?= mock
RUN_ARGS ?=

.PHONY: run test setup bench clean replicate

# (Re)create the virtual environment and install the project when pyproject.toml changes.
$(BIN)/.installed: pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $@

setup: $(BIN)/.installed

# The main job: the paper's Section 5.2 scenario, closed loop through MAVLink
# (simulator, mock autopilot and companion as processes), report written.
run: setup
	$(BIN)/quadlink run $(SCENARIO) --mode $(MODE) $(RUN_ARGS)

# The whole test suite. pytest's exit code 5 (no tests collected) is a failure.
test: setup
	@$(BIN)/python -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: no tests were collected" >&2; exit 1; fi; exit $$rc

# Every experiment of the paper's Section 5 (5.2 with three controllers, 5.3 through PX4 when
# QUADLINK_PX4_SITL is set, the mock otherwise, the sensitivity rows), one document:
# $(REPLICATE_OUT)/replication.md. REPLICATE_ARGS=--quick for 4 s flights (a smoke check).
REPLICATE_OUT  ?= runs/replicate
REPLICATE_ARGS ?=
replicate: setup
	$(BIN)/quadlink replicate --out $(REPLICATE_OUT) $(REPLICATE_ARGS)

bench: setup
	$(BIN)/python -m bridge.bench

clean:
	rm -rf $(VENV) runs .pytest_cache
