# Where the official eclipse/zenoh image cannot be pulled (an air-gapped lab, a machine without a
# registry): the project's own Python router (grasp_stabilizer.shared.runtime.router, the same zenoh
# version as the services) stands in, from the robot image, reading the same router.json5.
#   docker compose -f docker-compose.yml -f deploy/compose.router-python.yml up -d
# make deploy-test picks it by itself when the official image cannot be pulled (--router auto).
services:
  router:
    image: grasp-stabilizer-robot:${GS_ROBOT_TAG:-0.2.0}  # the robot side's release
    command: ["python", "-m", "grasp_stabilizer.shared.runtime.router", "--config", "/etc/zenoh/router.json5"]
