# Every target creates (or reuses) .venv, so `make demo` and `make test` are the whole set-up.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test test-scale lint bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e '.[train,sim,dev,report]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/python scripts/demo.py

test: $(STAMP)
	$(BIN)/ruff check edgetraj tests benchmarks scripts
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q
	$(BIN)/python benchmarks/ci_latency.py

# Many drives and sweeps on Ray: installs the scale and sweep extras (pinned by
# constraints.txt), runs their tests.
test-scale: $(STAMP)
	$(BIN)/pip install -q -c constraints.txt -e '.[scale,sweep]'
	$(BIN)/python -m pytest -q tests/test_scale.py tests/test_frame_store.py tests/test_sweep.py

bench: $(STAMP)
	$(BIN)/pip install -q -c constraints.txt -e '.[bench]'
	$(BIN)/python benchmarks/run_latency.py

clean:
	rm -rf $(VENV) demo runs build dist *.egg-info
