# One Dockerfile, one pyproject, three images (docker-compose.yml builds each target):
#   robot   - hand_io: the base dependencies only (zenoh, msgpack, pydantic, numpy): no torch,
#             no mujoco, no rerun, for the robot's weak onboard computer
#   sim     - sim_hand: + mujoco (and rerun for monitoring)
#   compute - search_collector, trainer, optimizer, the viewer: + torch, safetensors, pyarrow, rerun
#             (TORCH_INDEX picks the CPU or a CUDA build of torch)
ARG PYTHON_IMAGE=python:3.11-slim

FROM ${PYTHON_IMAGE} AS source
WORKDIR /app
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY apps ./apps
COPY deploy/config ./deploy/config
COPY deploy/zenoh ./deploy/zenoh
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
RUN useradd --create-home --uid 10001 grasp && mkdir -p /data && chown grasp /data

FROM source AS robot
RUN pip install .
USER grasp
CMD ["python", "-m", "grasp_stabilizer.services.hand_io", "--config", "/app/deploy/config/compose.json"]

FROM source AS sim
# MuJoCo's software renderer needs no GPU; the simulation itself needs no display
RUN pip install ".[sim,viz]"
USER grasp
CMD ["python", "-m", "grasp_stabilizer.services.sim_hand", "--config", "/app/deploy/config/compose.json"]

FROM source AS compute
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --index-url "${TORCH_INDEX}" torch && pip install ".[ml,viz]"
USER grasp
CMD ["python", "-m", "grasp_stabilizer.services.optimizer", "--config", "/app/deploy/config/compose.json"]
