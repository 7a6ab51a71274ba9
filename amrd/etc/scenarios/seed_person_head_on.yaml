# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8). A person walks back and forth along the top gap (above the
# central obstacle) where the robot's path runs east, a little toward the wall side (y = 3.2:
# their edge 0.06 m inside the robot's lane): going west they meet the robot head-on in the 1.3 m
# gap. Their loop (2.9 m each way at 0.9 m/s, 6.4 s round) is shorter than the robot's time
# along the gap, so they meet it head-on whenever it gets there (a walk made once missed a robot
# a few seconds late or early).
# Expected: succeeded, no collision.
obstacles:
  - {type: person, radius: 0.25, speed_mps: 0.9, waypoints: [[4.2, 3.2], [1.3, 3.2]], loop: true, start_s: 8}
