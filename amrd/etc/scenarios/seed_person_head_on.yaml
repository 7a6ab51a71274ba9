# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8). A person walks from the goal's corner toward the robot along
# the top gap (above the central obstacle) where the robot's path runs, a little toward the wall
# side, then away down the left side: they meet head-on in the 1.3 m gap.
# Expected: succeeded, no collision.
obstacles:
  - {type: person, radius: 0.25, speed_mps: 0.9, waypoints: [[4.2, 3.2], [1.3, 3.2], [-0.2, 1.8], [-0.2, -0.2]], start_s: 8}
