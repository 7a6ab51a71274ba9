# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8). A person walks back and forth across the robot's path right
# of the central obstacle (x = 3.2, from the top wall to the bottom and back, 0.8 m/s): the robot
# slows or stops while the person crosses in front of it, then arrives.
# Expected: succeeded, no collision (a person walking into a stopped robot is not counted).
obstacles:
  - {type: person, radius: 0.25, speed_mps: 0.8, waypoints: [[3.2, 3.2], [3.2, -0.2]], loop: true, start_s: 0}
