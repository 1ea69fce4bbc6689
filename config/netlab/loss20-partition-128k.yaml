# The issue's example: from the start 20 % loss each way on every host, every host capped at
# 128 kbit/s, and 25 s into the mission drones {1, 2} cut from {3, 4, 5} for 15 s (the ground
# station, in neither group, still hears both sides).
name: loss20-partition-128k
events:
  - {at: launch, loss: {hosts: all, pct: 20}}
  - {at: launch, rate: {hosts: all, kbit_s: 128}}
  - {at_s: 25, for_s: 15, partition: [[1, 2], [3, 4, 5]]}
