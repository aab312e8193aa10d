# Two commands do everything on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
# The CPU build of torch is installed first, pinned, so that no requirement pulls a CUDA build.
TORCH_SPEC ?= torch==2.13.0
DEMO_DIR ?= runs/demo
SEED ?= 0

.PHONY: install test test-slow demo bench clean

install: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

# one worker per core, each taking whole test files (their module fixtures are built once)
test: $(STAMP)
	$(PY) -m pytest -q -m "not slow" -n auto --dist loadfile

# the slow checks also exercise the optional extras (pomdp-py for the planner benchmark, Ray)
# and the research probes (research/tests)
test-slow: $(STAMP)
	$(PY) -m pip install --quiet -e ".[test,bench,ray]"
	$(PY) -m pytest -q -m slow tests research/tests

# the main job end to end on small settings (a few minutes): data, a model, its diagnostic,
# planning with it and with the Oracle, and a tiny sweep of the paper's experiment
demo: $(STAMP)
	mkdir -p $(DEMO_DIR)
	$(VENV)/bin/delip collect --episodes 1000 --seed $(SEED) --out $(DEMO_DIR)/random.npz --force
	$(VENV)/bin/delip info $(DEMO_DIR)/random.npz
	$(VENV)/bin/delip train --data $(DEMO_DIR)/random.npz --seed $(SEED) --out $(DEMO_DIR)/model.pt --force --time-budget-s 60 --init-guide-steps 300 --no-progress
	$(VENV)/bin/delip evaluate-model --model $(DEMO_DIR)/model.pt --out $(DEMO_DIR)/model_eval.json --force
	$(VENV)/bin/delip plan --model $(DEMO_DIR)/model.pt --episodes 3 --seed $(SEED) --out $(DEMO_DIR)/plan_delip.json --force --no-progress
	$(VENV)/bin/delip plan --oracle --episodes 3 --seed $(SEED) --out $(DEMO_DIR)/plan_oracle.json --force --no-progress
	rm -rf $(DEMO_DIR)/sweep
	$(VENV)/bin/delip experiment --preset tiny --seed $(SEED) --out $(DEMO_DIR)/sweep --no-progress
	@echo "demo done: model diagnostic $(DEMO_DIR)/model_eval.png, sweep figure $(DEMO_DIR)/sweep/return_regret.png"

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
