# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8) (`make sim`'s path: up the left side, then east through the
# gap above the central obstacle at y ~ 2.8). A cart stands across the way round the bottom of
# the central obstacle (the robot plans round the people it sees, and with that way open it
# went round the bottom and nobody came at its side), so the robot takes the top gap, and two
# people come at its sides:
# - one fast (1.2 m/s) across the left side at y = 1.0 once, from the right, reaching the
#   robot's way at about 9 s as it drives up (the monitor judges where they will be; the
#   navigator waits while they cross the path ahead). Back and forth, 2.6 s a round, they kept
#   the only way closed: the robot waited there 120 s and failed blocked;
# - one (0.9 m/s) back and forth along the top gap at y = 3.14, overlapping the robot's lane by
#   0.13 m (their edge at y 2.89, the robot's left side at 3.02): they overtake the robot from
#   behind and walk into its left side while it drives east at the seed law's 0.14 m/s, and
#   pass it head-on on the way back (it waits for them: they walk into its front corner). Their
#   loop (2.7 m each way, 6 s a round) is shorter than the robot's 20 s along the gap, so they
#   meet it there whenever it gets there. The robot must not turn or drive into them; a person
#   walking into a robot that does not move toward them is counted in contacts_total, not
#   against the robot (collisions).
# Expected: succeeded, no collision; people touch the robot's side (contacts_total > 0).
obstacles:
  - {type: box, x: 2.1, y: 0.2, length: 0.4, width: 1.4}
  - {type: person, radius: 0.25, speed_mps: 1.2, waypoints: [[1.4, 1.0], [-0.3, 1.0]], start_s: 8.5}
  - {type: person, radius: 0.25, speed_mps: 0.9, waypoints: [[0.9, 3.14], [3.6, 3.14]], loop: true, start_s: 5}
