"""Error hierarchy.

`InputError` means the user's data or request is at fault: the API maps it to a 4xx and the worker to a
failed job whose message the user can act on. Any other exception is our bug.
"""


class TgvoError(Exception):
    """Base of every error tgvo raises on purpose."""


class InputError(TgvoError):
    """The user's input (a file, an archive, a log, parameters) is invalid; the message says what and where.

    Attributes:
        code: a short machine-readable reason, e.g. ``"archive_unsafe_entry"``.
    """

    def __init__(self, message: str, code: str = "invalid_input") -> None:
        super().__init__(message)
        self.code = code


class CancelledError(TgvoError):
    """A job was cancelled by its owner while it ran."""
