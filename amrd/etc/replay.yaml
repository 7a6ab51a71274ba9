# amrd on a recording instead of devices: the algorithm services only, fed by `amrd replay`.
#   amrd run --config etc/replay.yaml --recorded-clock &
#   amrd replay run.mcap --connect tcp/127.0.0.1:7448 --topics scan mcu/feedback
# Replay only what these services do not publish themselves (the scan, the MCU's feedback; not
# odom, pose, amcl/*, costmap/*). With --recorded-clock the daemon's clock follows the recording's
# `clock` topic, so stamp-age checks judge recorded scans as they were judged live. The AMCL initial
# pose (amcl.initial_pose) must be where the recording starts: the seed room's start here.
robot_id: amr1
services: [map_server, scan_matcher, amcl, costmap]

bus:
  mode: peer
  listen: [tcp/127.0.0.1:7448]     # beside a live daemon's 7447 on the same machine
  connect: []
  multicast_scouting: false

map_server:
  map_file: etc/maps/seed_room.yaml
