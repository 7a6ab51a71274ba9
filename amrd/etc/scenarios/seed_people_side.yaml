# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8) (`make sim`'s path: up the left side, then east along the top
# gap at y ~ 2.8). Two people come at the robot's sides:
# - one fast (1.2 m/s) back and forth across the left side at y = 1.0, coming at the robot's
#   right as it drives up (the monitor judges where they will be and stops);
# - one (0.9 m/s) back and forth along the top gap at y = 3.12, a body's width off the robot's
#   lane: their edge (y 2.87) reaches 0.14 m into the robot's left side (y 3.01), so they
#   overtake the robot from behind and brush its left side as it drives east, and pass it
#   head-on on the way back. Their loop (2.8 m each way, 6.2 s round) is shorter than the
#   robot's 10-15 s along the gap, so they meet it there whenever the robot gets there (no
#   timing to tune to the machine); the robot must not turn or drive into them (a person
#   walking into a robot that does not move toward them is not counted against it).
# Expected: succeeded, no collision; people touch the robot's side (contacts, not collisions).
obstacles:
  - {type: person, radius: 0.25, speed_mps: 1.2, waypoints: [[1.3, 1.0], [-0.25, 1.0]], loop: true, start_s: 3}
  - {type: person, radius: 0.25, speed_mps: 0.9, waypoints: [[0.9, 3.12], [3.7, 3.12]], loop: true, start_s: 5}
