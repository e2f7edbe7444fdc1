"""Reading and validating the files of shared/DATA.md: logs, operating points, drops."""

from hydrapos.io.tables import DataError, read_log, read_logs, read_points

__all__ = ["DataError", "read_log", "read_logs", "read_points"]
