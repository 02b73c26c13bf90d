"""The onboard agent: lifecycle, control loop, safety layer, neighbour table, flight record."""

from flockctl.agent.config import AgentConfig, AgentParams, SafetyParams, SwarmParams, load_agent_config
from flockctl.agent.runner import Agent, ExitCode, SystemClock

__all__ = [
    "Agent",
    "AgentConfig",
    "AgentParams",
    "ExitCode",
    "SafetyParams",
    "SwarmParams",
    "SystemClock",
    "load_agent_config",
]
