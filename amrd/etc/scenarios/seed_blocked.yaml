# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: failed blocked
# Start (0, 0, 0), goal (3.8, 2.8). Both ways round the central obstacle are closed by boxes that
# are not on the robot's map: there is no way to the goal.
# Expected: failed with the reason `blocked`, the robot stopped, no collision.
obstacles:
  - {type: box, x: 2.1, y: 2.85, length: 0.4, width: 1.3}
  - {type: box, x: 2.1, y: 0.2, length: 0.4, width: 1.4}
