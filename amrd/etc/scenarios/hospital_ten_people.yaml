# map: etc/maps/hospital_floor.yaml
# start: 14 18 0
# goals: 51,18 51,51 14,51 14,18 51,18
# expect: succeeded
# set: controller.law=rpp controller.rpp.lookahead_m=0.6 controller.rpp.min_approach_speed_mps=0.15 slam.use_wheel_odometry=true
# Five trips between corridor crossings: start (14, 18, 0), goals (51, 18), (51, 51), (14, 51),
# (14, 18), (51, 18). Corridors are 2.6 m wide (horizontal at y = 18, 51, 84; vertical at
# x = 14, 51, 88). Ten people walk the corridors on the robot's route, back and forth in lanes
# beside its centre line, two of them through the crossings where the robot stops (in a lane 0.9-1.0 m
# off the goal: the robot stands there between trips, and these people do not walk round it).
# The robot runs as a delivery robot would on such a floor: the regulated pure pursuit law
# (Nav2's, look-ahead 0.6 m; its approach speed 0.15 m/s, just above the duty-cycle dead band of
# 0.138 m/s, the slowest the wheels turn: a slower request is raised to it by the duty-cycle
# layer anyway, so this only says what the robot really does) and the wheel odometry as the scan matcher's
# prediction (in a featureless 2.6 m corridor the people walking along it are what the matcher
# would otherwise lock onto).
# Expected: every trip succeeded, no collision.
obstacles:
  - {type: person, radius: 0.25, speed_mps: 1.1, waypoints: [[18.0, 17.25], [47.0, 17.25]], loop: true}
  - {type: person, radius: 0.25, speed_mps: 0.9, waypoints: [[46.0, 18.75], [20.0, 18.75]], loop: true, start_s: 5}
  - {type: person, radius: 0.2, speed_mps: 1.3, waypoints: [[30.0, 18.8], [42.0, 18.8]], loop: true, start_s: 12}
  - {type: person, radius: 0.25, speed_mps: 1.0, waypoints: [[50.25, 24.0], [50.25, 46.0]], loop: true}
  - {type: person, radius: 0.3, speed_mps: 0.8, waypoints: [[51.75, 44.0], [51.75, 26.0]], loop: true, start_s: 8}
  - {type: person, radius: 0.25, speed_mps: 1.2, waypoints: [[46.0, 50.25], [20.0, 50.25]], loop: true}
  - {type: person, radius: 0.25, speed_mps: 0.9, waypoints: [[22.0, 51.75], [44.0, 51.75]], loop: true, start_s: 20}
  - {type: person, radius: 0.25, speed_mps: 1.0, waypoints: [[13.25, 46.0], [13.25, 23.0]], loop: true, start_s: 3}
  - {type: person, radius: 0.25, speed_mps: 1.1, waypoints: [[52.0, 11.0], [52.0, 25.0]], loop: true, start_s: 15}
  - {type: person, radius: 0.25, speed_mps: 1.0, waypoints: [[8.0, 51.9], [20.0, 51.9]], loop: true, start_s: 6}
