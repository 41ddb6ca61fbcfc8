# Two commands on a fresh machine:  `make demo`  and  `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
DEMO   ?= demo_out
TORCH_LOCAL ?= 2.13.0

.PHONY: install demo test lint bench clean schemas

$(PY):
	$(PYTHON) -m venv $(VENV)

# Where a CPU wheel of torch lies on disk (pip's find-links), take it first so that the
# project's plain `torch>=2.3` is already satisfied; elsewhere pip resolves torch normally.
install: $(PY)
	@$(PY) -c "import torch" 2>/dev/null || \
	  $(PY) -m pip install -q "torch==$(TORCH_LOCAL)" 2>/dev/null || true
	$(PY) -m pip install -q -e ".[dev,ray]"

demo: install
	$(VENV)/bin/bimacs synth $(DEMO)/release
	$(VENV)/bin/bimacs ingest $(DEMO)/release --out $(DEMO)/dataset --name synth
	$(VENV)/bin/bimacs build-graphs $(DEMO)/dataset --out $(DEMO)/shards
	$(VENV)/bin/taskgraph cv --shards $(DEMO)/shards --out $(DEMO)/cv --model mpnn \
	  --seeds 1 --epochs 1 --max-steps 20

test: install
	$(PY) -m pytest -q -n 2 --dist loadgroup  # loadgroup: the Ray tests share one worker

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

bench: install
	$(PY) benchmarks/ingest.py

schemas: install
	$(VENV)/bin/bimacs schemas schemas

clean:
	rm -rf $(DEMO) .pytest_cache
