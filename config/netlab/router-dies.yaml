# Client mode: the router the drones use dies 10 s into the mission (swarm-sim --net lab
# --net-zenoh client: the swarm loses every link; client2: the clients fail over to router 2).
name: router-dies
events:
  - {at_s: 10, kill_router: 1}
