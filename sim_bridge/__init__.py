"""sim_bridge: N PX4-like simulated multicopters speaking MAVLink over UDP.

Never imports flockctl: the agent and the simulated vehicle meet only at MAVLink bytes.
"""

__version__ = "0.1.0"
