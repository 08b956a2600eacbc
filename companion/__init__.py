"""The companion computer's program: human model, belief, forecast, planner, pipeline and daemon.

It never imports ``sitl`` or ``tools``: it must run on a real drone beside a real autopilot.
"""
