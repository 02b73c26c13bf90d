"""flockctl: position-only flocking for PX4 drones.

Packages:
    flockctl.model      pure numpy core (parameters, kernels, neighbours, metrics)
    flockctl.sim        batch simulator reproducing the paper
"""

__version__ = "0.1.0"
