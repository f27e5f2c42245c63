# Every target creates (or reuses) .venv, so `make demo` and `make test` are the whole set-up.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test test-scale test-npu test-bench lint bench clean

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
	$(BIN)/pip install -q -c constraints.txt -e '.[scale,sweep,ddp]'
	$(BIN)/python -m pytest -q tests/test_scale.py tests/test_frame_store.py tests/test_sweep.py tests/test_ddp.py

# The Ethos-U target (docs/npu.md): its own venv, since the npu extra pins typing_extensions
# below what constraints.txt pins (constraints-npu.txt says why); ~2.2 GB, not needed by `test`.
NPU_VENV := .venv-npu
NPU_STAMP := $(NPU_VENV)/.installed

$(NPU_STAMP): pyproject.toml constraints-npu.txt
	test -x $(NPU_VENV)/bin/python || $(PY) -m venv $(NPU_VENV)
	$(NPU_VENV)/bin/pip install -q --upgrade pip
	$(NPU_VENV)/bin/pip install -q -c constraints-npu.txt -e '.[train,dev,npu]'
	touch $(NPU_STAMP)

test-npu: $(NPU_STAMP)
	$(NPU_VENV)/bin/python -m pytest -q tests/test_npu.py tests/test_stem.py::test_pair_stem_fits_the_ethos_u_rules

# The peers (OpenVINO, NNCF): installs the bench extra, runs their tests (no timing goals).
test-bench: $(STAMP)
	$(BIN)/pip install -q -c constraints.txt -e '.[bench]'
	$(BIN)/python -m pytest -q tests/test_bench_peers.py

bench: $(STAMP)
	$(BIN)/pip install -q -c constraints.txt -e '.[bench]'
	$(BIN)/python benchmarks/run_latency.py

clean:
	rm -rf $(VENV) $(NPU_VENV) demo runs build dist *.egg-info
