# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8). Five people walk loops close around the robot's way, hiding
# large parts of the walls from the LiDAR (beams much shorter than the map predicts): AMCL's pose
# must stay within tolerance (amcl.short_reading_rejection on; compared with it off in the bench).
# Expected: succeeded, localization error within tolerance throughout, no collision.
obstacles:
  - {type: person, radius: 0.25, speed_mps: 0.6, waypoints: [[0.9, -0.2], [0.9, 0.9], [-0.2, 0.9], [-0.2, -0.2]], loop: true}
  - {type: person, radius: 0.25, speed_mps: 0.7, waypoints: [[-0.2, 1.4], [0.2, 3.2]], loop: true, start_s: 2}
  - {type: person, radius: 0.3, speed_mps: 0.5, waypoints: [[1.2, 0.4], [3.0, 0.3], [3.0, 0.6]], loop: true, start_s: 1}
  - {type: person, radius: 0.25, speed_mps: 0.8, waypoints: [[1.4, 3.25], [4.2, 3.25]], loop: true, start_s: 4}
  - {type: person, radius: 0.2, speed_mps: 0.6, waypoints: [[4.2, 0.6], [4.2, 2.3]], loop: true, start_s: 3}
