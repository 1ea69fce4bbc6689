# The default demo mission (same as config/swarm.yaml's mission section): take off, form the
# pentagon, fly 30 m north, change to a line, hold, land. Keys: see docs/config.md, "mission".
steps:
  - takeoff: {}
  - form: {shape: polygon, spacing_m: 4.0}
  - move: {north_m: 30.0, east_m: 0.0, speed_m_s: 2.0}
  - form: {shape: line}
  - hold: {duration_s: 3.0}
  - land: {}
coordinated_start_timeout_s: 20.0
on_signal: land
