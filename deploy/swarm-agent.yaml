# /etc/swarm-agent/swarm.yaml: the shared swarm config on every drone's companion computer.
# Installed by deploy/install.sh (never overwritten once you edit it). Every key is documented
# in docs/config.md; unknown keys are errors. Check it with:  agent check-config /etc/swarm-agent/swarm.yaml
# Per-drone differences go in `drones:` below or in /etc/swarm-agent/N.env (SWARM_AGENT_ARGS).

swarm:
  name: field             # EDIT: must match the router's ACL (gen_router_config.py --swarm field)
  ids: [1, 2, 3, 4, 5]    # EDIT: every drone of the swarm (= MAVLink system ids)
  origin: null            # EDIT for real flights: {lat_deg: .., lon_deg: .., alt_m: ..}; null = first drone's home

graph:
  kind: ring

formation:
  shape: polygon
  spacing_m: 6.0          # keep well above safety_distance_m outdoors
  heading_deg: 0.0
  altitude_m: 10.0
  centre_ned_m: [0.0, 0.0]

control:
  rate_hz: 50             # 50 Hz leaves headroom on a Raspberry Pi; raise after checking `agent report`
  max_speed_xy_m_s: 2.0
  max_speed_z_m_s: 1.0
  max_accel_m_s2: 2.0

safety:
  filter: cbf
  safety_distance_m: 3.0
  min_altitude_m: 3.0
  max_altitude_m: 40.0
  geofence_ned_m: null    # EDIT: [[n_min, n_max], [e_min, e_max], [d_min, d_max]] around your field

neighbours:
  stale_after_s: 0.3
  lost_after_s: 1.5

fc:
  # Default link; per drone override with --fc in N.env. Serial needs the dialout group (the unit has it).
  url: "serial:/dev/ttyAMA0:921600"
  profile: auto
  # MAVLink 2 signing: a key file readable only by the swarm-agent user (chmod 600), the same key
  # set on the autopilot (MAVProxy: `signing setup <passphrase>`, or SETUP_SIGNING over USB).
  # With it, unsigned or wrongly signed frames from the autopilot link are refused and counted.
  signing_key_file: null  # e.g. /etc/swarm-agent/mavlink-signing.key

zenoh:
  # Secured deployment: client of the swarm's router over mutual TLS (deploy/zenoh/, docs/operations.md).
  # The file is used as-is; the zenoh keys below it are then ignored.
  config_file: zenoh/drone-client.json5
  mode: client

mission:
  steps:
    - takeoff: {}
    - form: {shape: polygon, spacing_m: 6.0}
    - hold: {duration_s: 10.0}
    - land: {}
  coordinated_start_timeout_s: 60.0
  on_signal: land

logging:
  dir: /var/log/swarm-agent   # the unit's LogsDirectory: MCAP flight logs, one file set per flight
  level: info
  mcap: true
  mcap_max_bytes: 268435456

drones: {}
# drones:
#   3:
#     fc: {url: "udpin:0.0.0.0:14540", profile: px4}
