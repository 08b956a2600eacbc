"""A PX4-like MAVLink quadrotor: near-hover dynamics, the FaSTrack controller, disturbances.

It never imports ``companion`` or ``tools``: any MAVLink client can fly it.  In-process (no sockets)
use: ``sitl.vehicle.SimVehicle`` with a disturbance from ``sitl.disturbance.make_disturbance``;
over MAVLink: ``sitl.factory.make_autopilot`` + ``sitl.mavlink_endpoint.MavlinkEndpoint``, or
``wary sitl``.  See docs/sitl.md.
"""
