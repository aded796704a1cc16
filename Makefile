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
# on CI machines): docker-compose 1.29, in its own venv; its PyYAML 5.4 needs Cython < 3 to build, and
# it talks to an engine (make deploy-test) only with docker-py < 7 and requests < 2.32.
COMPOSE_VENV ?= .venv-compose
COMPOSE := $(COMPOSE_VENV)/bin/docker-compose

# make deploy-test: the compose deployment built and driven on a Docker engine (not part of make
# test). Every machine-specific input is a variable with the public default:
#   DEPLOY_BASE        a Python 3.11 base image (default python:3.11-slim; without a registry:
#                      deploy/make-base-image.sh makes local/python:3.11-bookworm from Debian)
#   DEPLOY_TORCH_INDEX where torch comes from (default the CPU index)
#   DEPLOY_TORCH_SPEC  which torch (default "torch")
#   DEPLOY_WHEELHOUSE  a folder of wheels preferred over the index (default none)
#   DEPLOY_ROUTER      auto | official | python (auto: eclipse/zenoh if it can be pulled)
DEPLOY_BASE ?=
DEPLOY_TORCH_INDEX ?=
DEPLOY_TORCH_SPEC ?=
DEPLOY_WHEELHOUSE ?=
DEPLOY_ROUTER ?= auto
DEPLOY_SCREENSHOT ?= runs/deploy-test/viewer.png

# make test TEST_WORKERS=0: the suite in one process (pytest-xdist off)
TEST_WORKERS ?= 2

.PHONY: env test demo bench deploy-test chaos-test skew-test upgrade-test contracts-snapshot clean

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_PIN)"
	$(PY) -m pip install -q -e ".[lab,dev]"
	@# compile the stabilizer's kernel once into numba's cache (~10 s), not on a service's first start
	$(PY) -m grasp_stabilizer.services.optimizer.engine.fused
	@touch $(STAMP)

$(COMPOSE):
	@test -x $(COMPOSE_VENV)/bin/python || $(PYTHON) -m venv $(COMPOSE_VENV)
	$(COMPOSE_VENV)/bin/python -m pip install -q --upgrade pip "cython<3" wheel setuptools
	$(COMPOSE_VENV)/bin/python -m pip install -q --no-build-isolation "pyyaml==5.4.1"
	$(COMPOSE_VENV)/bin/python -m pip install -q "docker-compose==1.29.2" "docker<7" "requests<2.32"

env: $(STAMP)

# the two environments are made side by side: each pip install keeps one core busy, and there are two
test:
	@$(MAKE) --no-print-directory -j2 $(STAMP) $(COMPOSE)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	GS_COMPOSE=$(COMPOSE) $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --durations=25 tests

# make demo HAND=myohand: the same story on another simulated hand (docs/hands.md)
HAND ?=
demo: $(STAMP)
	$(VENV)/bin/grasp-stabilizer demo $(if $(HAND),--hand $(HAND))

bench: $(STAMP)
	$(VENV)/bin/grasp-stabilizer bench optimizer --json runs/bench_optimizer.json

deploy-test: $(STAMP) $(COMPOSE)
	$(PY) -m devtools.deploy_test --compose $(COMPOSE) --router $(DEPLOY_ROUTER) \
	  --base "$(DEPLOY_BASE)" --torch-index "$(DEPLOY_TORCH_INDEX)" --torch-spec "$(DEPLOY_TORCH_SPEC)" \
	  --wheelhouse "$(DEPLOY_WHEELHOUSE)" --screenshot "$(DEPLOY_SCREENSHOT)"

# make chaos-test: the same deployment kept at work under a seeded schedule of faults for
# CHAOS_MINUTES (default 60; CHAOS_SEED replays a schedule), with the DEPLOY_* variables above
# (docs/reliability.md). No Docker engine: it says so and exits 0.
CHAOS_MINUTES ?= 60
CHAOS_SEED ?= 0
CHAOS_REPORT ?= runs/chaos/report.json
chaos-test: $(STAMP) $(COMPOSE)
	$(PY) -m devtools.chaos --chaos $(CHAOS_MINUTES) --seed $(CHAOS_SEED) --report "$(CHAOS_REPORT)" \
	  --compose $(COMPOSE) --router $(DEPLOY_ROUTER) \
	  --base "$(DEPLOY_BASE)" --torch-index "$(DEPLOY_TORCH_INDEX)" --torch-spec "$(DEPLOY_TORCH_SPEC)" \
	  --wheelhouse "$(DEPLOY_WHEELHOUSE)"

# make skew-test: this release's robot side with the previous release's compute side and the
# reverse, through a real router; a trial must hold both ways (docs/design.md, "Versioned
# contracts"). The previous release comes from this repository's history. SKEW_WORK: where it is
# unpacked (and the logs). Then, where a Docker engine runs, the same both ways in the images:
# make upgrade-test (skipped, exit 0, where there is none).
SKEW_WORK ?= runs/skew
skew-test: $(STAMP) $(COMPOSE)
	$(PY) -m devtools.skew_test --work "$(SKEW_WORK)" --json "$(SKEW_WORK)/report.json" --control
	$(MAKE) upgrade-test

# make upgrade-test: the previous release's compose deployment, its compute side replaced by this
# release's images under a stabilized trial while hand-IO holds the hand, then the reverse skew
# (robot side new, compute side rolled back); the DEPLOY_* variables above
upgrade-test: $(STAMP) $(COMPOSE)
	$(PY) -m devtools.upgrade_test --compose $(COMPOSE) --router $(DEPLOY_ROUTER) \
	  --base "$(DEPLOY_BASE)" --torch-index "$(DEPLOY_TORCH_INDEX)" --torch-spec "$(DEPLOY_TORCH_SPEC)" \
	  --wheelhouse "$(DEPLOY_WHEELHOUSE)"

# make contracts-snapshot: record a message type's new schema version in
# shared/contracts/schemas.json after bumping it (refuses a change made without a bump)
contracts-snapshot: $(STAMP)
	$(PY) -m grasp_stabilizer.shared.contracts.schemas --write

clean:
	rm -rf $(VENV) $(COMPOSE_VENV) runs
