# map: etc/maps/seed_room.yaml
# start: 0 0 0
# goals: 3.8,2.8
# expect: succeeded
# Start (0, 0, 0), goal (3.8, 2.8). The robot goes up the left side of the room on a diagonal
# (heading about 1.21 rad from (0.28, 0.56) to (0.98, 2.5)) at the seed law's pace (about
# 0.14 m/s there). A person comes up behind it, 0.56 m to the left of its lane (centre to
# centre: 0.08 m between their body and the robot's left side), overtakes it at 1.2 m/s, cuts
# into its lane and stops there, about half a metre in front of it, for 10 s (looking at a
# door sign), then walks off to the room's top-left corner. The robot must not turn into them as they
# pass, must stop for them rather than drive into them as they cut in, and then wait or go round.
# They step out (appear) behind the robot at 10 s, when it is on the diagonal: standing there
# from the start they closed that way at the first plan, and the robot went round the bottom.
# (A second entry is the same person standing on: one vanishes where the other appears.)
# Expected: succeeded, no collision.
obstacles:
  - {type: person, radius: 0.25, speed_mps: 1.2, waypoints: [[-0.3, 0.6], [0.29, 2.16], [0.95, 2.34]], appear_s: 10, start_s: 10, vanish_s: 24}
  - {type: person, radius: 0.25, speed_mps: 0.8, waypoints: [[0.95, 2.34], [0.3, 2.9], [-0.2, 3.1]], appear_s: 24, start_s: 24}
