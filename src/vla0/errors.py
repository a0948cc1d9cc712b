"""Errors that mean "the user's input is wrong": the CLI prints them as one line."""


class UserError(Exception):
    """A problem with the user's input (bad path, unknown key, bad value)."""
