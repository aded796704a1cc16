# Every target sets up the environment itself on a fresh machine: `make test` and `make demo`
# are the only commands a newcomer needs.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# torch is pinned here (not in pyproject) so CPU machines take the CPU build; the pyproject range
# stays loose so GPU machines may install a CUDA build.
TORCH_PIN ?= torch==2.13.0
STAMP  := $(VENV)/.installed
# A real parser of the compose format for the deployment tests (no Docker engine or compose plugin
# on CI machines): docker-compose 1.29, in its own venv; its PyYAML 5.4 needs Cython < 3 to build.
COMPOSE_VENV ?= .venv-compose
COMPOSE := $(COMPOSE_VENV)/bin/docker-compose

.PHONY: env test demo bench clean

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_PIN)"
	$(PY) -m pip install -q -e ".[ml,sim,viz,dev]"
	@touch $(STAMP)

$(COMPOSE):
	@test -x $(COMPOSE_VENV)/bin/python || $(PYTHON) -m venv $(COMPOSE_VENV)
	$(COMPOSE_VENV)/bin/python -m pip install -q --upgrade pip "cython<3" wheel setuptools
	$(COMPOSE_VENV)/bin/python -m pip install -q --no-build-isolation "pyyaml==5.4.1"
	$(COMPOSE_VENV)/bin/python -m pip install -q "docker-compose==1.29.2"

env: $(STAMP)

test: $(STAMP) $(COMPOSE)
	GS_COMPOSE=$(COMPOSE) $(PY) -m pytest -q tests

demo: $(STAMP)
	$(VENV)/bin/grasp-stabilizer demo

bench: $(STAMP)
	$(VENV)/bin/grasp-stabilizer bench optimizer --json runs/bench_optimizer.json

clean:
	rm -rf $(VENV) $(COMPOSE_VENV) runs
