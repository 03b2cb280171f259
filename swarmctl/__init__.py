"""swarmctl: the ground station that flies pursuer UAVs with a learned policy over MAVLink."""

__version__ = "0.1.0"
