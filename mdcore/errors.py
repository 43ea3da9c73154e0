"""Errors meant for the user: the CLI prints each as one line, never a traceback."""


class MdError(Exception):
    """Bad input or an impossible request; the message says what to fix."""


class MeshError(MdError):
    """A mesh file that cannot be used, named with the problem."""


def reject_unknown(values, known, what: str) -> None:
    """Raise :class:`MdError` naming the keys of ``values`` not in ``known`` (configs read
    back from JSON are strict: a typo must not be silently ignored).

    :param what: what the keys are, e.g. ``"UNet3DConfig field(s)"``.
    """
    unknown = sorted(set(values) - set(known), key=str)
    if unknown:
        raise MdError(
            f"unknown {what} {', '.join(map(str, unknown))}; known: {', '.join(sorted(known))}"
        )


def one_line(exc: BaseException, limit: int = 200) -> str:
    """``Type: message`` of a library's exception on one line, cut to ``limit`` characters,
    for the MdError that names the file it came from."""
    text = " ".join(str(exc).split()) or "no details"
    return f"{type(exc).__name__}: {text[:limit]}"
