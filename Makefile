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

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

# the slow checks also exercise the optional extras (pomdp-py for the planner benchmark, Ray)
test-slow: $(STAMP)
	$(PY) -m pip install --quiet -e ".[test,bench,ray]"
	$(PY) -m pytest -q -m slow

demo: $(STAMP)
	mkdir -p $(DEMO_DIR)
	$(VENV)/bin/delip collect --episodes 200 --seed $(SEED) --out $(DEMO_DIR)/random.npz --force
	$(VENV)/bin/delip info $(DEMO_DIR)/random.npz

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
