# One Dockerfile, one pyproject, three images (docker-compose.yml builds each target):
#   robot   - hand_io: the base dependencies only (zenoh, msgpack, pydantic, numpy, typer, rich):
#             no torch, no mujoco, no rerun, for the robot's weak onboard computer
#   sim     - sim_hand: + mujoco (and rerun for monitoring)
#   compute - search_collector, trainer, optimizer, the viewer: + torch, safetensors, pyarrow, rerun
#
# Build arguments (docker-compose.yml passes them from GS_* variables), never edits:
#   PYTHON_IMAGE  any Python 3.11 base with venv (default python:3.11-slim; an air-gapped machine:
#                 deploy/make-base-image.sh makes one from Debian's packages)
#   TORCH_INDEX   where torch comes from: the CPU index (default), a CUDA index
#                 (https://download.pytorch.org/whl/cu126 ...), or any mirror
#   TORCH_SPEC    which torch (default "torch"; e.g. "torch==2.13.0")
#   and deploy/wheels/: a local wheelhouse preferred over the index (see its README)
#
# Layers go from slow-and-stable to fast-and-changing: dependencies first (from pyproject.toml via
# deploy/requirements.py, so the version ranges live once), the source last, so a code change
# rebuilds in seconds.
ARG PYTHON_IMAGE=python:3.11-slim

# the requirements of each image, from pyproject.toml: later stages copy only their list, so a
# change to pyproject.toml that leaves an image's dependencies alone leaves its layers cached
FROM ${PYTHON_IMAGE} AS reqs
WORKDIR /req
COPY pyproject.toml deploy/requirements.py ./
RUN python3 requirements.py > robot.txt && python3 requirements.py sim viz > sim.txt \
    && python3 requirements.py ml viz > compute.txt

FROM ${PYTHON_IMAGE} AS base
# a venv: the same on python:3.11-slim and on Debian's python3 (which forbids a system pip install)
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1 \
    VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH
RUN python3 -m venv /opt/venv \
    && useradd --create-home --uid 10001 grasp && mkdir -p /data && chown grasp /data
WORKDIR /app

# the source, once: every image copies it from here, then installs it without dependencies
FROM ${PYTHON_IMAGE} AS src
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY apps ./apps
COPY lab ./lab
COPY deploy/config ./deploy/config
COPY deploy/zenoh ./deploy/zenoh

FROM base AS robot
COPY --from=reqs /req/robot.txt /tmp/req.txt
RUN pip install -r /tmp/req.txt
COPY --from=src /app /app
RUN pip install --no-deps . && rm -rf build
USER grasp
CMD ["python", "-m", "grasp_stabilizer.services.hand_io", "--config", "/app/deploy/config/compose.json"]

FROM base AS sim
# MuJoCo simulates on the CPU; the simulation needs no display or GPU
COPY --from=reqs /req/sim.txt /tmp/req.txt
RUN pip install -r /tmp/req.txt
COPY --from=src /app /app
RUN pip install --no-deps . && rm -rf build
USER grasp
CMD ["python", "-m", "grasp_stabilizer.services.sim_hand", "--config", "/app/deploy/config/compose.json"]

# torch in a stage of its own: the wheelhouse is copied here only, so no image carries its files
# (after robot and sim: the classic builder builds every stage before its target)
FROM base AS torch
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_SPEC=torch
COPY deploy/wheels /wheels
RUN pip install --find-links /wheels --index-url "${TORCH_INDEX}" "${TORCH_SPEC}"

FROM base AS compute
COPY --from=torch /opt/venv /opt/venv
# torch is already there, so the ml extra's "torch" range is met and pip leaves it alone
COPY --from=reqs /req/compute.txt /tmp/req.txt
RUN pip install -r /tmp/req.txt
COPY --from=src /app /app
RUN pip install --no-deps . && rm -rf build
# the stabilizer's compiled kernel, built into the image (site-packages is not the service user's
# to write: numba's cache lives apart)
ENV NUMBA_CACHE_DIR=/var/cache/grasp-numba
RUN mkdir -p "$NUMBA_CACHE_DIR" && python -m grasp_stabilizer.services.optimizer.engine.fused && chown -R grasp "$NUMBA_CACHE_DIR"
USER grasp
CMD ["python", "-m", "grasp_stabilizer.services.optimizer", "--config", "/app/deploy/config/compose.json"]
