"""FaSTrack calibration: vehicle limits -> HJ reachability -> tracking-error bound E and controller.

A leaf library: it imports nothing else from the project.
"""
