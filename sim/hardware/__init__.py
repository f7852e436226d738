"""The robot on the bus: SBv2's 24 spool modules as their firmware would run them
(``module_firmware``) on a simulated CAN bus around an ``Episode`` (``robot_bus``), so the
onboard service can fly the simulated robot unchanged (``sim.hil``)."""
