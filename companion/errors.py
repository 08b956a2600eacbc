"""Errors a user's input can cause.  They subclass ValueError so the CLI prints them as one line."""


class InputError(ValueError):
    """A file, message or flag that wary refuses, with a message that says what and where."""
