"""The mock SITL: MAVLink systems that behave as PX4 and ArduPilot multicopters do.

This package is the vehicle emulator only. The domain it flies (scenarios, the world
model and its kinematics, the evader, frames, the clock, signing, the fault description)
lives in :mod:`swarmcore`, which the policy and the ground station import too; nothing in
the ground station imports this package but the embedded launcher and the commands that
start a mock.
"""
