"""The one exception type the CLI reports as a single line with exit code 2."""


class UserError(Exception):
    """Bad input a user can fix: the message names the thing and the fix."""
