# Quickstart: `make demo`, then `make test`. Both create .venv and install on first use.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install demo test lint bench system-deps clean

# uv (from PyPI) installs in seconds what pip takes most of a minute for. The install ends by
# having numba compile SLAM's kernels into its cache (about 15 s), so that no first run or test
# pays for it.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet uv
	$(BIN)/uv pip install --quiet --compile-bytecode --python $(BIN)/python -e '.[test]'
	$(BIN)/python -c "from operators.slam.operator import compile_kernels; compile_kernels()"
	touch $(STAMP)

install: $(STAMP)

# System packages the tests need (browser, nftables, iproute2); installs only what is missing.
system-deps:
	./scripts/install-system-deps.sh

demo: $(STAMP)
	$(BIN)/trailflow run dataflow.yaml

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# One pytest worker more than cores (at most 5): about a third of the suite's time is spent waiting
# on operator processes, routers and links, which the spare worker fills.
WORKERS ?= $(shell n=$$(nproc); echo $$(( n + 1 < 5 ? n + 1 : 5 )))

test: $(STAMP) system-deps lint
	$(BIN)/python -m pytest -q -ra -n $(WORKERS) --dist loadgroup --durations=15

bench: $(STAMP)
	$(BIN)/uv pip install --quiet --python $(BIN)/python --override benchmarks/overrides.txt -e '.[test,bench]'
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
