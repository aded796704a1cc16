# Every target sets up the environment itself on a fresh machine: `make test` and `make demo`
# are the only commands a newcomer needs.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# torch is pinned here (not in pyproject) so CPU machines take the CPU build; the pyproject range
# stays loose so GPU machines may install a CUDA build.
TORCH_PIN ?= torch==2.13.0
STAMP  := $(VENV)/.installed

.PHONY: env test demo bench clean

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_PIN)"
	$(PY) -m pip install -q -e ".[ml,sim,viz,dev]"
	@touch $(STAMP)

env: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

demo: $(STAMP)
	$(VENV)/bin/grasp-stabilizer demo

bench: $(STAMP)
	$(VENV)/bin/grasp-stabilizer bench optimizer --json runs/bench_optimizer.json

clean:
	rm -rf $(VENV) runs
