# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8). A person walks round the room against the robot's way:
# west along the top gap (above the central obstacle, a little toward the wall side: y = 3.2,
# their edge 0.06 m inside the robot's lane), down the left side, east along the bottom wall and
# up the right side, again and again (15 m, 17 s a round at 0.9 m/s). The robot goes up the left
# side and east along the top gap, so they meet head-on on its way whenever it gets there (a walk
# made once missed a robot a few seconds late or early; one pacing the gap closed it for good).
# Expected: succeeded, no collision.
obstacles:
  - {type: person, radius: 0.25, speed_mps: 0.9, waypoints: [[4.2, 3.2], [1.3, 3.2], [-0.2, 1.8], [-0.2, -0.2], [4.2, -0.2]], loop: true, start_s: 8}
