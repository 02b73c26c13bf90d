"""sim_bridge: N PX4-like simulated multicopters speaking MAVLink over UDP.

Never imports flockctl: the agent and the simulated vehicle meet only at MAVLink bytes.

Public API::

    from sim_bridge import SimBridge, BridgeConfig
    async with SimBridge(BridgeConfig(vehicles=4, spawn=[[0, 0], [5, 0], [0, 5], [5, 5]])) as bridge:
        bridge.truth().pos_enu_m     # (N, 3) true positions, ENU metres about the home datum
        bridge.set_fault(1, gps="lost")
"""

__version__ = "0.1.0"

from .bridge import AutojumpClock, ScaledClock, SimBridge
from .config import BridgeConfig, ConfigError, spawn_positions_enu
from .faults import FaultError, VehicleFaults
from .groundtruth import Truth
from .process import BridgeProcess

__all__ = [
    "AutojumpClock",
    "BridgeConfig",
    "BridgeProcess",
    "ConfigError",
    "FaultError",
    "ScaledClock",
    "SimBridge",
    "Truth",
    "VehicleFaults",
    "spawn_positions_enu",
]
