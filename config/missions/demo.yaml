# swarm-sim's default mission (`swarm-sim --drones 5`, `make demo`): take off, form the
# pentagon, fly the formation 30 m north, change to a line, land.
# A mission file holds the keys of the config's `mission:` section (docs/config.md, "mission").
steps:
  - takeoff: {}                                   # to formation.altitude_m (5 m in config/swarm.yaml)
  - form: {shape: polygon, spacing_m: 4.0}        # the pentagon, 4 m sides
  - move: {north_m: 30.0, east_m: 0.0, speed_m_s: 2.0}
  - form: {shape: line, spacing_m: 4.0}           # line abreast, 4 m apart
  - hold: {duration_s: 3.0}
  - land: {}
coordinated_start_timeout_s: 20.0
step_settle_error_m: 0.3
step_timeout_s: 60.0
on_signal: land
