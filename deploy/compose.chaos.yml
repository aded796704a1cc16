# An override for `make chaos-test` (python -m devtools.chaos --chaos MINUTES): the shared
# data volume is size-limited (a tmpfs of GS_CHAOS_DATA_MB, default 256) so that filling it to
# the brim never fills the host's disk; it lives while any container uses it, so it survives
# a container's restart. The services read their config from GS_CONFIG_FILE (default: the
# shipped deploy/config/compose.json), so a run can set the control rate by config.
x-config: &config
  volumes:
    - ${GS_CONFIG_FILE:-./deploy/config/compose.json}:/app/deploy/config/compose.json:ro

services:
  hand_io: *config
  sim_hand: *config
  search_collector: *config
  trainer: *config
  optimizer: *config
  monitor_relay: *config

volumes:
  grasp-data:
    driver_opts:
      type: tmpfs
      device: tmpfs
      o: "size=${GS_CHAOS_DATA_MB:-256}m"
