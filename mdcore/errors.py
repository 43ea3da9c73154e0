"""Errors meant for the user: the CLI prints each as one line, never a traceback."""


class MdError(Exception):
    """Bad input or an impossible request; the message says what to fix."""


class MeshError(MdError):
    """A mesh file that cannot be used, named with the problem."""
