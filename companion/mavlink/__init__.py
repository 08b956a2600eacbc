"""The companion's MAVLink side, one piece per capability (MAVSDK style) over one transport.

- :mod:`.link`: the pymavlink connection, receive thread, subscriptions (no vehicle logic).
- :mod:`.peer`: the autopilot the link locked on (address, system id); everyone else is refused.
- :mod:`.heartbeat`: our 1 Hz onboard-computer heartbeat; the autopilot's; loss and regain.
- :mod:`.offboard`: SET_POSITION_TARGET_LOCAL_NED (position + velocity) streamed at a steady rate.
- :mod:`.action`: arm, disarm, modes (PX4 custom modes / ArduPilot GUIDED), takeoff, land.
- :mod:`.telemetry`: position/velocity (room frame), mode, armed, landed state.
- :mod:`.streams`: SET_MESSAGE_INTERVAL for the telemetry read, retried until it comes (ArduPilot).
- :mod:`.authority`: a disarm, mode change or failsafe the companion did not command.
"""
