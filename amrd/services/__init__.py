"""Coroutine services, by registry name (the names used in the config's ``services`` list).

Each entry is ``module:Class``; the daemon imports only the services it runs.
"""

REGISTRY: dict[str, str] = {
    # chapter 3: LiDAR and MCU link
    "lidar": "amrd.services.lidar:LidarService",
    "i2c_writer": "amrd.services.i2c_writer:I2CWriterService",
    "uart_reader": "amrd.services.uart_reader:UartReaderService",
    # chapter 4: scan matching and localization
    "scan_matcher": "amrd.services.scan_matcher:ScanMatcherService",
    "amcl": "amrd.services.amcl:AmclService",
    # chapter 5: map, planning, tracking and control
    "map_server": "amrd.services.map_server:MapServerService",
    "planner": "amrd.services.planner:PlannerService",
    "navigator": "amrd.services.navigator:NavigatorService",
    "controller": "amrd.services.controller:ControllerService",
    # issue 12: the obstacle layer from the scans
    "costmap": "amrd.services.costmap:CostmapService",
    # the motor path after the controller (docs/architecture.md, the command chain)
    "arbiter": "amrd.services.arbiter:ArbiterService",
    "collision_monitor": "amrd.services.collision_monitor:CollisionMonitorService",
    # issue 14: the flight recorder (the bus to rotating MCAP files)
    "recorder": "amrd.services.recorder:RecorderService",
    "viewer": "amrd.services.viewer:ViewerService",
    # simulation (sim config only): the embedded world, LiDAR and MCU emulators
    "sim_world": "amrd.services.sim_world:SimWorldService",
    # test helper: a service that crashes on purpose (supervision tests)
    "crashy": "amrd.services.crashy:CrashyService",
}
