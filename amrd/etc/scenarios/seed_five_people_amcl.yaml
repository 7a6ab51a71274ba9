# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# loc_tolerance_m: 0.25
# Start (0, 0, 0), goal (3.8, 2.8). Five people walk loops round and across the robot's way (in
# front of the start, up the left side, along the top wall, below and right of the central
# obstacle), hiding large parts of the walls from the LiDAR (beams much shorter than the map
# predicts); they walk on when the robot is in their way. AMCL's pose must stay within tolerance
# (amcl.laser_short_reading_rejection; compared with it off in tests/test_sim_obstacles_amcl.py).
# Expected: succeeded, localization error within tolerance throughout, no collision.
obstacles:
  - {type: person, radius: 0.25, speed_mps: 0.6, waypoints: [[1.35, -0.25], [1.35, 0.8], [1.05, 0.8], [1.05, -0.25]], loop: true, start_s: 6}
  - {type: person, radius: 0.25, speed_mps: 0.7, waypoints: [[-0.2, 1.4], [0.2, 3.2]], loop: true, start_s: 2}
  - {type: person, radius: 0.3, speed_mps: 0.5, waypoints: [[1.2, 0.4], [3.0, 0.3], [3.0, 0.6]], loop: true, start_s: 1}
  - {type: person, radius: 0.25, speed_mps: 0.8, waypoints: [[1.4, 3.25], [4.2, 3.25]], loop: true, start_s: 4}
  - {type: person, radius: 0.2, speed_mps: 0.6, waypoints: [[4.2, 0.6], [4.2, 2.3]], loop: true, start_s: 3}
