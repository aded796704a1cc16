# grasp-stabilizer on one machine, or split between a robot and a compute box.
#
#   deploy/make-secrets.sh                       # once: passwords (.env), users, TLS certificates
#   docker compose up -d                         # everything here: router, the five services (CPU)
#   COMPOSE_PROFILES=gpu docker compose up -d    # ... with trainer and optimizer on an NVIDIA GPU
#   docker compose --profile viewer up -d        # ... and a Rerun viewer on :9876 / :9090
#
# Robot side only (router, hand_io; a real hand's bridge joins as user "bridge"):
#   docker compose up -d router hand_io
# Compute side only, against the robot's router (TLS across machines):
#   GS_ROUTER=tls/robot.local:7448 docker compose up -d --no-deps trainer optimizer search_collector
#
# Every service is a client of the router with an explicit endpoint (no multicast across
# containers), authenticates as its own user, and the router's access control lets only hand_io
# publish the hand state and only the controllers publish commands (deploy/zenoh/router.json5).

# Image builds take their base and torch from GS_* variables (deploy/Dockerfile): the defaults are
# python:3.11-slim and the CPU index; e.g. GS_PYTHON_IMAGE=local/python:3.11-bookworm from
# deploy/make-base-image.sh on a machine without a registry.
x-build-args: &build_args
  PYTHON_IMAGE: "${GS_PYTHON_IMAGE:-python:3.11-slim}"
  TORCH_INDEX: "${GS_TORCH_INDEX:-https://download.pytorch.org/whl/cpu}"
  TORCH_SPEC: "${GS_TORCH_SPEC:-torch}"

x-service: &service
  restart: unless-stopped
  volumes:
    - grasp-data:/data
    - ${GS_SECRETS_DIR:-./deploy/secrets}/ca.crt:/etc/grasp/secrets/ca.crt:ro
  environment: &env
    PYTHONUNBUFFERED: "1"
  healthcheck: &health
    interval: 10s
    timeout: 8s
    retries: 3
    start_period: 30s

services:
  router:
    image: eclipse/zenoh:1.10.2  # the eclipse-zenoh version of pyproject.toml
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/router.json5"]
    ports:
      - "${GS_ROUTER_PORT:-7447}:7447"  # tcp, this machine
      - "${GS_ROUTER_TLS_PORT:-7448}:7448"  # tls, between machines
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
      - ${GS_SECRETS_DIR:-./deploy/secrets}:/etc/zenoh/secrets:ro

  hand_io:
    <<: *service
    image: grasp-stabilizer-robot:${GS_ROBOT_TAG:-0.2.0}
    build: { context: ., dockerfile: deploy/Dockerfile, target: robot, args: *build_args }
    command: ["python", "-m", "grasp_stabilizer.services.hand_io", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"hand_io\""]
    environment: { <<: *env, GRASP_ZENOH_PASSWORD: "${GS_PW_HAND_IO:?run deploy/make-secrets.sh first}" }
    healthcheck: { <<: *health, test: ["CMD", "python", "-m", "grasp_stabilizer.shared.runtime.health", "hand_io", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"hand_io\""] }
    depends_on: [router]

  sim_hand:
    <<: *service
    image: grasp-stabilizer-sim:${GS_ROBOT_TAG:-0.2.0}
    build: { context: ., dockerfile: deploy/Dockerfile, target: sim, args: *build_args }
    command: ["python", "-m", "grasp_stabilizer.services.sim_hand", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"sim_hand\"", "--set", "monitor.sink=\"${GS_MONITOR_SINK:-none}\"", "--set", "monitor.url=\"${GS_MONITOR_URL:-rerun+http://viewer:9876/proxy}\"", "--set", "monitor.recording_id=\"${GS_RECORDING_ID:-grasp-stabilizer}\""]
    environment: { <<: *env, GRASP_ZENOH_PASSWORD: "${GS_PW_SIM_HAND:?run deploy/make-secrets.sh first}" }
    healthcheck: { <<: *health, test: ["CMD", "python", "-m", "grasp_stabilizer.shared.runtime.health", "sim_hand", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"sim_hand\""] }
    depends_on: [router]

  search_collector:
    <<: *service
    image: grasp-stabilizer-compute:${GS_COMPUTE_TAG:-0.2.0}
    build: { context: ., dockerfile: deploy/Dockerfile, target: compute, args: *build_args }
    command: ["python", "-m", "grasp_stabilizer.services.search_collector", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"search_collector\"", "--set", "monitor.sink=\"${GS_MONITOR_SINK:-none}\"", "--set", "monitor.url=\"${GS_MONITOR_URL:-rerun+http://viewer:9876/proxy}\"", "--set", "monitor.recording_id=\"${GS_RECORDING_ID:-grasp-stabilizer}\""]
    environment: { <<: *env, GRASP_ZENOH_PASSWORD: "${GS_PW_SEARCH_COLLECTOR:?run deploy/make-secrets.sh first}" }
    healthcheck: { <<: *health, test: ["CMD", "python", "-m", "grasp_stabilizer.shared.runtime.health", "search_collector", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"search_collector\""] }
    depends_on: [router]

  trainer:
    <<: *service
    image: grasp-stabilizer-compute:${GS_COMPUTE_TAG:-0.2.0}
    build: { context: ., dockerfile: deploy/Dockerfile, target: compute, args: *build_args }
    profiles: ["cpu"]
    command: ["python", "-m", "grasp_stabilizer.services.trainer", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"trainer\"", "--set", "monitor.sink=\"${GS_MONITOR_SINK:-none}\"", "--set", "monitor.url=\"${GS_MONITOR_URL:-rerun+http://viewer:9876/proxy}\"", "--set", "monitor.recording_id=\"${GS_RECORDING_ID:-grasp-stabilizer}\""]
    environment: { <<: *env, GRASP_ZENOH_PASSWORD: "${GS_PW_TRAINER:?run deploy/make-secrets.sh first}" }
    healthcheck: { <<: *health, test: ["CMD", "python", "-m", "grasp_stabilizer.shared.runtime.health", "trainer", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"trainer\""] }
    depends_on: [router]

  optimizer:
    <<: *service
    image: grasp-stabilizer-compute:${GS_COMPUTE_TAG:-0.2.0}
    build: { context: ., dockerfile: deploy/Dockerfile, target: compute, args: *build_args }
    profiles: ["cpu"]
    command: ["python", "-m", "grasp_stabilizer.services.optimizer", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"optimizer\"", "--set", "monitor.sink=\"${GS_MONITOR_SINK:-none}\"", "--set", "monitor.url=\"${GS_MONITOR_URL:-rerun+http://viewer:9876/proxy}\"", "--set", "monitor.recording_id=\"${GS_RECORDING_ID:-grasp-stabilizer}\""]
    environment: { <<: *env, GRASP_ZENOH_PASSWORD: "${GS_PW_OPTIMIZER:?run deploy/make-secrets.sh first}" }
    healthcheck: { <<: *health, test: ["CMD", "python", "-m", "grasp_stabilizer.shared.runtime.health", "optimizer", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"optimizer\""] }
    depends_on: [router]

  # the same two on an NVIDIA GPU (COMPOSE_PROFILES=gpu instead of the default cpu)
  trainer-gpu:
    <<: *service
    image: grasp-stabilizer-compute-cuda:${GS_COMPUTE_TAG:-0.2.0}
    build: { context: ., dockerfile: deploy/Dockerfile, target: compute, args: { <<: *build_args, TORCH_INDEX: "${GS_TORCH_CUDA_INDEX:-https://download.pytorch.org/whl/cu126}" } }
    profiles: ["gpu"]
    command: ["python", "-m", "grasp_stabilizer.services.trainer", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"trainer\"", "--set", "train.device=\"cuda\"", "--set", "monitor.sink=\"${GS_MONITOR_SINK:-none}\"", "--set", "monitor.url=\"${GS_MONITOR_URL:-rerun+http://viewer:9876/proxy}\"", "--set", "monitor.recording_id=\"${GS_RECORDING_ID:-grasp-stabilizer}\""]
    environment: { <<: *env, GRASP_ZENOH_PASSWORD: "${GS_PW_TRAINER:?run deploy/make-secrets.sh first}" }
    healthcheck: { <<: *health, test: ["CMD", "python", "-m", "grasp_stabilizer.shared.runtime.health", "trainer", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"trainer\""] }
    deploy: &gpu
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    depends_on: [router]

  optimizer-gpu:
    <<: *service
    image: grasp-stabilizer-compute-cuda:${GS_COMPUTE_TAG:-0.2.0}
    build: { context: ., dockerfile: deploy/Dockerfile, target: compute, args: { <<: *build_args, TORCH_INDEX: "${GS_TORCH_CUDA_INDEX:-https://download.pytorch.org/whl/cu126}" } }
    profiles: ["gpu"]
    command: ["python", "-m", "grasp_stabilizer.services.optimizer", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"optimizer\"", "--set", "stabilizer.device=\"cuda\"", "--set", "monitor.sink=\"${GS_MONITOR_SINK:-none}\"", "--set", "monitor.url=\"${GS_MONITOR_URL:-rerun+http://viewer:9876/proxy}\"", "--set", "monitor.recording_id=\"${GS_RECORDING_ID:-grasp-stabilizer}\""]
    environment: { <<: *env, GRASP_ZENOH_PASSWORD: "${GS_PW_OPTIMIZER:?run deploy/make-secrets.sh first}" }
    healthcheck: { <<: *health, test: ["CMD", "python", "-m", "grasp_stabilizer.shared.runtime.health", "optimizer", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"optimizer\""] }
    deploy: *gpu
    depends_on: [router]

  # live monitoring (GS_MONITOR_SINK=grpc docker compose --profile viewer up -d): sim_hand,
  # trainer and optimizer stream to this viewer; monitor_relay logs the robot's hand state from the
  # bus, since the robot image carries no rerun
  viewer:
    image: grasp-stabilizer-compute:${GS_COMPUTE_TAG:-0.2.0}
    build: { context: ., dockerfile: deploy/Dockerfile, target: compute, args: *build_args }
    profiles: ["viewer"]
    restart: unless-stopped
    # the Rerun server: services stream to rerun+http://viewer:9876/proxy (monitor.sink=grpc),
    # a browser or a desktop viewer connects to it
    command: ["python", "-m", "rerun", "--serve-web", "--bind", "0.0.0.0", "--web-viewer-port", "9090", "--port", "9876", "--server-memory-limit", "25%"]
    ports: ["${GS_VIEWER_PORT:-9876}:9876", "${GS_VIEWER_WEB_PORT:-9090}:9090"]

  monitor_relay:
    <<: *service
    image: grasp-stabilizer-compute:${GS_COMPUTE_TAG:-0.2.0}
    build: { context: ., dockerfile: deploy/Dockerfile, target: compute, args: *build_args }
    profiles: ["viewer"]
    command: ["grasp-stabilizer", "monitor-relay", "--config", "/app/deploy/config/compose.json", "--set", "bus.connect=[\"${GS_ROUTER:-tcp/router:7447}\"]", "--set", "bus.user=\"monitor_relay\"", "--set", "monitor.sink=\"grpc\"", "--set", "monitor.url=\"${GS_MONITOR_URL:-rerun+http://viewer:9876/proxy}\"", "--set", "monitor.recording_id=\"${GS_RECORDING_ID:-grasp-stabilizer}\""]
    environment: { <<: *env, GRASP_ZENOH_PASSWORD: "${GS_PW_MONITOR_RELAY:?run deploy/make-secrets.sh first}" }
    healthcheck: { disable: true }
    depends_on: [router, viewer]

volumes:
  grasp-data: {}
