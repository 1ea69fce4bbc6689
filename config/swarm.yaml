# The default 5-drone swarm: a pentagon on a ring graph, flown against `sitl-mock --count 5`.
# Every key is documented in docs/config.md; unknown keys are errors.
# Start by hand:  sitl-mock --count 5   then   agent --id 1 ... agent --id 5
# (swarm-sim generates its own Zenoh endpoints on free ports and ignores zenoh.port_base).

swarm:
  name: demo
  ids: [1, 2, 3, 4, 5]
  origin:                 # the shared NED frame; sitl-mock's default home (set your launch site in the field)
    lat_deg: 47.397742
    lon_deg: 8.545594
    alt_m: 488.0

graph:
  kind: ring              # 1-2-3-4-5-1

formation:
  shape: polygon
  spacing_m: 4.0          # pentagon side length
  heading_deg: 0.0
  altitude_m: 5.0
  centre_ned_m: [0.0, 0.0]

control:
  rate_hz: 100
  horizon_steps: 20
  mpc_dt_s: 0.05
  max_speed_xy_m_s: 3.0
  max_speed_z_m_s: 1.5
  max_accel_m_s2: 3.0
  mpc_time_limit_s: 0.003
  publish_divisor: 2      # state + plan on Zenoh at 50 Hz (the plan covers 1 s; decode cost is per message)

safety:
  filter: cbf
  safety_distance_m: 1.5
  min_altitude_m: 1.0
  max_altitude_m: 60.0
  geofence_ned_m: null

neighbours:
  stale_after_s: 0.15
  lost_after_s: 1.0
  proximity_radius_m: 15.0

fc:
  url: null               # drone N: udpin:127.0.0.1:(14540+N), where sitl-mock vehicle N sends
  port_base: 14540
  profile: auto

zenoh:
  mode: peer
  port_base: 7450         # loopback convention: drone N listens on tcp/127.0.0.1:(7450+N)
  multicast_scouting: false
  gossip_scouting: true
  lease_s: 1.0

mission:
  steps:
    - takeoff: {}
    - form: {shape: polygon, spacing_m: 4.0}
    - move: {north_m: 30.0, east_m: 0.0, speed_m_s: 2.0}
    - form: {shape: line}
    - hold: {duration_s: 3.0}
    - land: {}
  coordinated_start_timeout_s: 20.0
  on_signal: land

logging:
  dir: ~/.local/state/swarm-agent
  level: info
  mcap: true

# Per-drone overrides (deep-merged over the sections above), e.g.
# drones:
#   3:
#     fc: {url: "serial:/dev/ttyAMA0:921600", profile: ardupilot}
drones: {}
