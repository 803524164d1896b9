"""User-facing errors: the CLI prints them as one line and exits non-zero."""


class StemmapError(Exception):
    """A problem with the user's input or settings (not a bug): shown as one line."""


class InputError(StemmapError):
    """A file that is missing, unreadable, empty or of the wrong kind."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class NoTreesError(StemmapError):
    """No stem was found; the message says why."""


class RegistrationError(StemmapError):
    """Stations could not be brought into one frame."""
