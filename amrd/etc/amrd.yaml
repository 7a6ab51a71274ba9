# amrd on the robot (Jetson, real devices). Install as /etc/amrd/amrd.yaml; the systemd unit runs
#   amrd run --config /etc/amrd/amrd.yaml
# Every key not written here takes its default: `amrd check-config etc/amrd.yaml` prints them all,
# with units in the key names (_m, _s, _hz, _rad, ...). Relative paths are relative to the
# daemon's working directory (WorkingDirectory= in the unit).
robot_id: amr1

# Start order. Services stop in reverse order: i2c_writer (the motor path), last here, stops first
# and sends zero duty cycles while everything upstream still runs.
services: [map_server, lidar, scan_matcher, amcl, costmap, planner, navigator, controller, arbiter, collision_monitor, uart_reader, i2c_writer]

bus:
  mode: peer                       # the daemon is the hub; amrctl and remote tools connect as clients
  listen: [tcp/127.0.0.1:7447]     # loopback only. For a laptop on the robot's network use tls/0.0.0.0:7447 + an ACL (README)
  connect: []
  multicast_scouting: false
  shared_memory: false             # zenoh keeps each local client's 16 MB pool for good once used (README, soak)

logging:
  level: info                      # `amrd run --log-level debug` overrides it
  format: auto                     # JSON lines for journald (stdout is not a terminal under systemd)

supervisor:
  backoff_initial_s: 0.2
  backoff_max_s: 10.0
  max_restarts: 5
  window_s: 60.0
  health_period_s: 1.0
  stop_timeout_s: 3.0

systemd:
  notify: true
  watchdog: true

lidar:
  port: /dev/ttyUSB0               # RPLIDAR A3 through its USB adapter (a udev rule can give it a stable name)
  baudrate: 256000

mcu:
  control_mode: computer           # the seed's final set-up: the daemon computes the duty cycles
  i2c:
    backend: smbus2
    bus: 1                         # /dev/i2c-1 on the Jetson's 40-pin header
    address: 0x08
  uart:
    port: /dev/ttyTHS1             # Jetson UART on the 40-pin header
    baudrate: 115200

map_server:
  map_file: etc/maps/seed_room.yaml
