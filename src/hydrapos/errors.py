"""Errors that reach the user as one line: what is wrong, and where."""


class HydraposError(Exception):
    """Base of every error the command line prints as one line without a traceback."""


class ParameterError(HydraposError, ValueError):
    """A parameter file or value is invalid: the message names file, field and bound."""


class OperatingPointError(HydraposError, ValueError):
    """The requested operating point cannot exist (e.g. the pressure cannot move the load)."""


def read_toml(path, error: type[HydraposError], what: str) -> dict:
    """A TOML file as a table; an unreadable or invalid file is one ``error`` line naming it."""
    import tomllib
    from pathlib import Path

    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise error(f"{path}: cannot read {what} ({e.strerror})") from None
    except UnicodeDecodeError as e:  # (a binary file, or text in another encoding: TOML is UTF-8)
        raise error(f"{path}: not valid TOML: not UTF-8 text (byte {e.start}: {e.reason})") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML: {e}") from None
