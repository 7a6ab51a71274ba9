# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8) (`make sim`'s path: up the left side, along the top gap). Two
# people walk across the robot's lanes and into its sides: one fast (1.2 m/s) back and forth
# across the left side at y = 1.0, coming at the robot's right as it drives up; one slow
# (0.6 m/s) up and down the top gap at x = 2.1, coming at its left as it drives along. The robot
# must stop, not drive on into them (a person walking into a robot that does not move toward
# them is not counted), then arrive.
# Expected: succeeded, no collision.
obstacles:
  - {type: person, radius: 0.25, speed_mps: 1.2, waypoints: [[1.3, 1.0], [-0.25, 1.0]], loop: true, start_s: 3}
  - {type: person, radius: 0.25, speed_mps: 0.6, waypoints: [[2.1, 3.25], [2.1, 2.45]], loop: true, start_s: 5}
