"""Serving a gallery folder on 127.0.0.1 with the standard library (``md view --serve``)."""

from __future__ import annotations

import errno
from collections.abc import Callable
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from mdcore.errors import MdError

HOST = "127.0.0.1"


class _QuietHandler(SimpleHTTPRequestHandler):
    """Files of one folder, without a log line per request on stderr."""

    def log_message(self, format: str, *args) -> None:
        pass


def open_server(folder: Path, port: int) -> ThreadingHTTPServer:
    """A server of ``folder`` on 127.0.0.1:``port`` (0: a free port), not yet serving; only
    this machine reaches it.

    :raises MdError: the port is taken or not allowed."""
    handler = partial(_QuietHandler, directory=str(folder))
    try:
        return ThreadingHTTPServer((HOST, port), handler)
    except OSError as exc:
        why = "it is in use" if exc.errno == errno.EADDRINUSE else exc.strerror or str(exc)
        raise MdError(f"--port {port}: cannot serve on it ({why}); give another port") from None


def serve(server: ThreadingHTTPServer, on_ready: Callable[[str], None]) -> None:
    """Serve until Ctrl-C, after telling ``on_ready`` the page's URL."""
    host, port = server.server_address[:2]
    on_ready(f"http://{host}:{port}/index.html")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
