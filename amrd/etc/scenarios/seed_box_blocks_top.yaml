# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8) (`make sim`). The static plan goes up the left side and along
# the top, above the central obstacle (x 1.5..2.7, y 0.9..2.2). A cart left across that gap, not
# on the robot's map, closes it: the robot must replan round the bottom and arrive.
# Expected: succeeded, replans >= 1, no collision.
obstacles:
  - {type: box, x: 2.1, y: 2.85, length: 0.4, width: 1.3}
