"""Errors that reach the user as one line: what is wrong, and where."""


class HydraposError(Exception):
    """Base of every error the command line prints as one line without a traceback."""


class ParameterError(HydraposError, ValueError):
    """A parameter file or value is invalid: the message names file, field and bound."""


class OperatingPointError(HydraposError, ValueError):
    """The requested operating point cannot exist (e.g. the pressure cannot move the load)."""
