# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8) (`make sim`'s goal). The planned way goes up the left side
# and east through the gap above the central obstacle (x 1.5..2.7, y 0.9..2.2). A door across
# that gap at x = 2.5 (0.1 m thick, the gap's whole 1.3 m) closes while the robot drives toward
# it, about a metre ahead of it (it appears at 24 s: the robot is at the top of its diagonal,
# x ~ 0.9, at the seed law's pace) and stays closed. Not on the robot's map: the robot must
# stop short of it, replan round the bottom of the central obstacle and arrive.
# Expected: succeeded, replans >= 1, no collision.
obstacles:
  - {type: box, x: 2.5, y: 2.85, length: 0.1, width: 1.3, appear_s: 24}
