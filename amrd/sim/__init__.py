"""The embedded simulated world: it replaces only the hardware. From the drivers up, the code
that runs is the code that runs on the robot."""
