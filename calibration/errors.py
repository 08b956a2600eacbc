"""Errors a user's input can cause in calibration (bad vehicle files, artifacts, logs, flags).

``CalibrationError`` subclasses ``ValueError`` so the ``wary`` dispatcher prints it as one line.
"""


class CalibrationError(ValueError):
    """A vehicle file, artifact, log or flag calibration refuses; the message says what, where."""
