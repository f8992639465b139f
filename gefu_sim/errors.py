"""The exception types the CLI reports as a single line with exit code 2."""


class UserError(Exception):
    """Bad input a user can fix: the message names the thing and the fix."""


class CheckpointError(UserError):
    """A checkpoint or agent file that is missing, corrupt, or does not fit what it is used for."""
