"""Run ``md`` in a child process with the file operations of a checkpoint write wrapped, to
count them or to signal the process at one of them.

A checkpoint write calls ``os.open``, ``os.write``, ``os.fsync``, ``os.mkdir``,
``os.rename``, ``os.replace``, ``os.unlink``, ``os.rmdir`` and safetensors' ``save_file``
(what :mod:`mdcore.train.commit` and :func:`~mdcore.train.checkpoint.save_checkpoint` use,
``shutil.rmtree`` included). The child wraps each of them for the first checkpoint written
after step ``after`` (``mdcore.train.session.save_checkpoint``, wrapped too, marks it) and
either records their names (``point=None``) or sends ``signum`` to its own process just
before operation ``point``; ``point`` equal to the count sends it after the last one, as
the write returns. Production code has no hook for it. (loss.png, which is no part of a
checkpoint, is not drawn.)

The children are forked by a multiprocessing forkserver that imported torch and md once (a
fresh interpreter, so nothing is threaded when it forks): a child then costs its training
steps, not the four seconds of CPU an interpreter takes to import them.
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import os
import re
import signal
import sys
import threading
from pathlib import Path

import torch
from tqdm import tqdm

import md_cli.main
import mdcore.train.checkpoint
import mdcore.train.logs
import mdcore.train.session

OPERATIONS = ("open", "write", "fsync", "mkdir", "rename", "replace", "unlink", "rmdir")


def _warm_up() -> None:
    """What every child would otherwise do first, at a second of CPU each: torch's optimiser
    modules (the first Adam imports them), the registry's plugins. No tensor arithmetic: no
    thread pool before the forks."""
    torch.set_num_threads(1)  # the children train as one pytest worker per core does
    torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))])
    md_cli.main.build_cli()
    # tqdm's default lock is a multiprocessing one: a killed child would leak its semaphore
    tqdm.set_lock(threading.RLock())


_warm_up()


def _shown(value) -> str:
    """A path argument as the operations list shows it: its last two parts, tokens masked."""
    if not isinstance(value, str | os.PathLike):
        return ""
    name = "/".join(Path(value).parts[-2:])
    return re.sub(r"\.[0-9a-f]{16}\.tmp", ".TOKEN.tmp", name)


class Wrapped:
    """The operations of the first checkpoint write after step ``after``, counted or
    signalled at ``point``."""

    def __init__(self, after: int, point: int | None, signum: int, operations: Path) -> None:
        self.after, self.point, self.signum, self.operations = after, point, signum, operations
        self.active = self.done = False
        self.names: list[str] = []

    def _at(self, name: str) -> None:
        if self.active and len(self.names) == self.point:
            os.kill(os.getpid(), self.signum)
        if self.active:
            self.names.append(name)

    def wrap(self, module, attribute: str) -> None:
        real = getattr(module, attribute)

        def operation(*args, **kwargs):
            paths = " -> ".join(filter(None, map(_shown, args)))
            self._at(f"{attribute}({paths})")
            return real(*args, **kwargs)

        setattr(module, attribute, operation)

    def window(self, save):
        @functools.wraps(save)
        def save_checkpoint(run, config, *args, **kwargs):
            self.active = not self.done and config.step > self.after
            try:
                return save(run, config, *args, **kwargs)
            finally:
                if self.active:
                    self._at("end")
                    self.active, self.done = False, True
                    self.operations.write_text(json.dumps(self.names[:-1]))

        return save_checkpoint


def run_md(args: list[str], log: str, after: int, point: int | None, signum: int) -> None:
    """The child: ``md ARGS`` with stdout and stderr to ``log`` and the operations wrapped;
    their names go to ``LOG.operations.json``."""
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    # Ctrl-C as a shell's md has it (a background job's forkserver may inherit it ignored)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    wrapped = Wrapped(after, point, signum, Path(f"{log}.operations.json"))
    for name in OPERATIONS:
        wrapped.wrap(os, name)
    wrapped.wrap(mdcore.train.checkpoint, "save_file")
    session = mdcore.train.session
    session.save_checkpoint = wrapped.window(session.save_checkpoint)
    # loss.png is no part of a checkpoint, and drawing it took half of a child's CPU
    mdcore.train.logs.plot_loss = lambda run: None
    sys.argv = ["md", *args]
    md_cli.main.main()


@functools.cache
def _context():
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload([__name__])
    return context


def md(*args, log: Path, after: int = 0, point: int | None = None, signum: int = 0):
    """Run ``md ARGS`` in a child; returns its exit code (``-N``: killed by signal N) and
    output, and the operations counted (``None`` where no checkpoint came after ``after``)."""
    child = _context().Process(
        target=run_md, args=([str(a) for a in args], str(log), after, point, signum)
    )
    child.start()
    child.join(300)
    if child.exitcode is None:
        child.kill()
        child.join()
        raise AssertionError(f"md {' '.join(map(str, args))} did not end in 300 s")
    operations = Path(f"{log}.operations.json")
    counted = json.loads(operations.read_text()) if operations.is_file() else None
    return child.exitcode, Path(log).read_text(), counted
