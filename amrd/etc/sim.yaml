# amrd in the embedded simulated world: run it with `amrd sim` (or `make sim`), which builds the
# world in-process and hands it to the daemon; `amrd run --config etc/sim.yaml` has no world, so
# sim_world (and i2c_writer with the sim backend) would fail to start.
# sim_world starts first: it creates the RPLIDAR and MCU emulators on pseudo-terminals and, at run
# time, fills in lidar.port and mcu.uart.port with the pty paths (the values below are only
# placeholders and are overwritten), and hands the simulated I2C bus to i2c_writer through
# ctx.extras (mcu.i2c.backend: sim). Every other service is the same code as on the robot.
robot_id: amr1

services: [sim_world, map_server, lidar, scan_matcher, amcl, costmap, planner, navigator, controller, arbiter, collision_monitor, uart_reader, i2c_writer]

bus:
  mode: peer
  listen: [tcp/127.0.0.1:7447]
  multicast_scouting: false

logging:
  level: info
  format: auto

lidar:
  port: /dev/null                  # replaced by the sim world's RPLIDAR pty at run time

mcu:
  control_mode: computer
  i2c:
    backend: sim                   # the simulated I2C bus the MCU emulator listens on
  uart:
    port: /dev/null                # replaced by the sim world's MCU UART pty at run time

map_server:
  map_file: etc/maps/seed_room.yaml

sim:
  map_file: etc/maps/seed_room.yaml
  start: {x_m: 0.0, y_m: 0.0, theta_rad: 0.0}
  seed: 1
  time_scale: 1.0
  lidar:
    scan_rate_hz: 15.0
  physics:
    rate_hz: 200.0
