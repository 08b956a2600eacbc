"""FaSTrack calibration: vehicle limits -> HJ reachability -> tracking-error bound E and controller.

A leaf library: it imports nothing else from the project.

Modules: ``vehicle`` (limits TOML, per-axis systems, closed form), ``barrier`` (exact bound by
semipermeable barriers and bisection), ``controller`` (sampled FaSTrack controller and its
sampled-data bound), ``hji`` (grid HJI solver: the general path and cross-check), ``calibrate``
(puts them together), ``artifact`` (TrackingCertificate, npz + JSON manifest), ``montecarlo``
(adversarial check), ``logfit`` (empirical estimate from flight logs), ``cli`` (``wary
calibrate``).  See docs/calibration.md.
"""
