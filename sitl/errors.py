"""Errors a user of the SITL can cause (ValueError: ``wary sitl`` prints them as one line)."""


class SitlError(ValueError):
    """A flag, file or setting the SITL refuses, with a message that says what and why."""
