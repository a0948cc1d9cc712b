"""Errors that mean "the user's input is wrong": the CLI prints them as one line
(``vla0 <command>: error: ...``, exit 2); ``vla0 --debug`` also prints the traceback of the
exception a UserError was raised from."""


class UserError(Exception):
    """A problem with the user's input (bad path, unknown key, bad value)."""
