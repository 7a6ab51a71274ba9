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
# - one (0.9 m/s) round the room the robot's way: east along the top gap at y = 3.14,
#   overlapping the robot's lane by 0.13 m (their edge at y 2.89, the robot's left side at 3.02),
#   then down the right side, west along the bottom (through the cart: people are not stopped by
#   the physics) and up the left side, again and again (15 m, 17 s a round, shorter than the
#   robot's 20 s or more in the gap): they overtake the robot from behind in the gap and walk
#   into its left side while it drives east, whenever it gets there. Pacing the gap back and
#   forth instead (6 s a round) they held the robot in it until it failed blocked, and walking
#   it once they missed a robot a few seconds late. The robot must not turn or drive into them;
#   a person walking into a robot that does not move toward them is counted in contacts_total,
#   not against the robot (collisions).
# Expected: succeeded, no collision; people touch the robot's side (contacts_total > 0).
obstacles:
  - {type: box, x: 2.1, y: 0.2, length: 0.4, width: 1.4}
  - {type: person, radius: 0.25, speed_mps: 1.2, waypoints: [[1.4, 1.0], [-0.3, 1.0]], start_s: 8.5}
  - {type: person, radius: 0.25, speed_mps: 0.9, waypoints: [[0.5, 3.14], [3.6, 3.14], [4.15, 2.4], [4.15, -0.2], [-0.25, -0.2], [-0.25, 2.9]], loop: true, start_s: 5}
