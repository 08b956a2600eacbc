"""A PX4-like MAVLink quadrotor: near-hover dynamics, the FaSTrack controller, disturbances.

It never imports ``companion`` or ``tools``: any MAVLink client can fly it.
"""
