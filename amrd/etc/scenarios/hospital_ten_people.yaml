# map: etc/maps/hospital_floor.yaml
# start: 14 18 0
# goals: 51,18 51,51 14,51 14,18 51,18
# expect: succeeded
# Five trips between corridor crossings: start (14, 18, 0), goals (51, 18), (51, 51), (14, 51),
# (14, 18), (51, 18). Corridors are 2.6 m wide (horizontal at y = 18, 51, 84; vertical at
# x = 14, 51, 88). Ten people walk the corridors on the robot's route, back and forth in lanes
# beside its centre line, and across the crossings.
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
  - {type: person, radius: 0.25, speed_mps: 1.1, waypoints: [[51.0, 14.0], [51.0, 22.0]], loop: true, start_s: 15}
  - {type: person, radius: 0.25, speed_mps: 1.0, waypoints: [[10.0, 51.0], [18.0, 51.0]], loop: true, start_s: 6}
