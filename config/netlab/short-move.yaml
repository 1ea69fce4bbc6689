# A short mission for the network lab's tests: take off, form the pentagon, fly it 15 m north
# (a move for partitions and dead routers to strike), land.
steps:
  - takeoff: {}
  - form: {shape: polygon, spacing_m: 4.0}
  - move: {north_m: 15.0, east_m: 0.0, speed_m_s: 2.0}
  - land: {}
coordinated_start_timeout_s: 20.0
step_settle_error_m: 0.3
step_timeout_s: 60.0
on_signal: land
