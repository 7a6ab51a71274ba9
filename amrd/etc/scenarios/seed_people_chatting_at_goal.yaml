# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8). Two people stand and chat on the robot's goal, one on each
# side of it (centres 0.55 m apart, 0.3-0.35 m from the goal: the robot cannot stand there
# without touching them) for 45 s, then walk off together down the right side of the room.
# The robot (at the goal's end of the top gap after about 35 s at the seed law's pace) finds
# its goal taken: it must wait for them (a goal someone stands on is waited for, not refused,
# as a blocked way; navigator.blocked_timeout_s is 30 s) and arrive once they have gone.
# Expected: succeeded, no collision.
obstacles:
  - {type: person, radius: 0.25, speed_mps: 0.9, waypoints: [[3.6, 3.0], [4.1, 2.4], [4.1, 0.6]], start_s: 46}
  - {type: person, radius: 0.25, speed_mps: 0.9, waypoints: [[4.05, 2.65], [4.15, 2.0], [3.8, 0.4]], start_s: 45}
