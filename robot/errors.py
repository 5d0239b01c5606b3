"""The error family the command line turns into a clear message and a non-zero exit."""


class UgrtError(Exception):
    """A refusal the user must act on: bad input, degenerate data, a failed gate."""


class DegenerateError(UgrtError):
    """The data cannot determine the unknowns (too few stations, parallel axes, empty depth...)."""


class NotConvergedError(UgrtError):
    """An optimiser or registration did not reach an acceptable solution."""


class SafetyError(UgrtError):
    """A plan or motion failed a safety gate; nothing was (or will be) moved."""
