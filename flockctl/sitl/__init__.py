"""The SITL side of flockctl: the vehicles a SITL swarm flies (``sim_bridge`` or real PX4 SITL).

``flockctl.sitl.px4``: real PX4 SITL instances started from a PX4 build folder, their ground
truth (SIH's own stream) and PX4's own failure injection (docs/px4_sitl.md).
"""
