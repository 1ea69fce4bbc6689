# A short mission for quick SITL tests: take off, form the pentagon, change to a line, land.
steps:
  - takeoff: {}
  - form: {shape: polygon, spacing_m: 4.0}
  - form: {shape: line, spacing_m: 3.0}
  - land: {}
step_timeout_s: 30.0
