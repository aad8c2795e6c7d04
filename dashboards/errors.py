"""The dashboards' errors, in a module that imports nothing (the CLI names them without loading MLflow)."""


class SelectionError(LookupError):
    """The runs asked for do not exist or there are none; the message says what is there."""


class ReportOutputError(Exception):
    """A report's ``--out`` folder holds a link, or a file no report of this tool wrote, where the report would
    write; the message names it and what to do."""
