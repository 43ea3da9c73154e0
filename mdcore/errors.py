"""Errors meant for the user: the CLI prints each as one line, never a traceback."""


class MdError(Exception):
    """Bad input or an impossible request; the message says what to fix."""


class FieldError(MdError):
    """A value that cannot stand, named by the field (argument or config key) that holds it:
    a library caller reads ``steps=0: ...``; md's command line names the flag that set it
    (``--steps 0: ...``).

    :ivar field: the field's name, e.g. ``free_last``.
    :ivar value: the value given.
    :ivar problem: what is wrong and what to give instead, e.g. ``must be at least 1``.
    """

    def __init__(self, field: str, value: object, problem: str) -> None:
        super().__init__(f"{field}={value!r}: {problem}")
        self.field = field
        self.value = value
        self.problem = problem


class MeshError(MdError):
    """A mesh file that cannot be used, named with the problem."""


def one_line(exc: BaseException, limit: int = 200) -> str:
    """``Type: message`` of a library's exception on one line, cut to ``limit`` characters,
    for the MdError that names the file it came from."""
    text = " ".join(str(exc).split()) or "no details"
    return f"{type(exc).__name__}: {text[:limit]}"
