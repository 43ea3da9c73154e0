"""A folder of generated shapes as md's verbs write it (``md sample``, ``md complete``,
``md interpolate``): per shape a grid record (``STEM.safetensors``, which ``md extract``
reads) and a mesh file unless the shape has no surface, and one line of a JSON-lines log per
shape. Each shape's files and its log line are written as soon as it is done, so the folder
always holds whole shapes and a log that lists them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mdcore.atomic import atomic_write_text, ensure_folder, write_error
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.mesh_io import save_mesh
from mdcore.geometry.tetgrid import TetGrid
from mdcore.records.manifest import json_object
from mdcore.records.record import GridRecord, save_record


class SampleSet:
    """Writes the shapes of one run of a verb into ``out``.

    :param out: the folder (made if missing).
    :param log: the log's file name in ``out`` (``samples.jsonl``); it starts empty, or with
        ``resume`` it keeps the lines of earlier runs whose files are whole (:attr:`earlier`).
    :param grid: the grid the states are on, and ``deform_scale`` their offsets' scale.
    :param fmt: the mesh files' format: ``obj``, ``ply`` or ``glb``.
    """

    def __init__(
        self,
        out: str | Path,
        log: str,
        *,
        grid: TetGrid,
        deform_scale: float,
        fmt: str = "obj",
        resume: bool = False,
    ) -> None:
        self.out = ensure_folder(out)
        self.log = self.out / log
        self.grid = grid
        self.deform_scale = deform_scale
        self.fmt = fmt
        #: the lines of earlier runs kept on ``resume``: shapes whose files are whole
        self.earlier = self._whole_lines() if resume else []
        #: lines written by this run, and the sum of their ``seconds``
        self.written = 0
        self.seconds = 0.0
        self._last_index = max((line["index"] for line in self.earlier), default=-1)
        self._in_order = True
        atomic_write_text(self.log, "".join(_text(line) for line in self.earlier))

    def _whole_lines(self) -> list[dict[str, Any]]:
        """The log's lines that name whole files: a line cut by a kill, or one whose record
        or mesh is gone, is dropped (its shape is made again)."""
        if not self.log.is_file():
            return []
        kept = []
        for text in self.log.read_text(encoding="utf-8", errors="replace").splitlines():
            line = json_object(text)
            if line is None or not isinstance(line.get("index"), int):
                continue
            record, mesh = line.get("record"), line.get("mesh")
            if not self._is_file(record) or not (mesh is None or self._is_file(mesh)):
                continue
            kept.append(line)
        return kept

    def _is_file(self, name: Any) -> bool:
        """Whether ``name`` is a file of the folder (a plain name, never a path out of it)."""
        return isinstance(name, str) and Path(name).name == name and (self.out / name).is_file()

    def write(
        self,
        stem: str,
        x: np.ndarray,
        mesh: Mesh,
        *,
        record: Mapping[str, Any],
        line: Mapping[str, Any],
    ) -> dict[str, Any]:
        """``STEM.safetensors`` from the grid state x [V, 4] (SDFs ±1) with ``record`` as
        its metadata, ``STEM.<fmt>`` from ``mesh`` unless it is empty, then the log line:
        ``line`` with the shape's ``faces``, ``mesh`` (null when empty) and ``record``.

        :returns: the log line written.
        """
        state = torch.from_numpy(np.asarray(x, dtype=np.float32))
        grid_record = GridRecord(
            sdf=state[:, 0],
            deform=state[:, 1:],
            grid=self.grid.name,
            resolution=self.grid.resolution,
            deform_scale=self.deform_scale,
            metadata=dict(record),
        )
        save_record(self.out / f"{stem}.safetensors", grid_record)
        mesh_file = None
        if not mesh.is_empty:
            mesh_file = f"{stem}.{self.fmt}"
            save_mesh(mesh, self.out / mesh_file)
        written = {
            **line,
            "faces": mesh.num_faces,
            "mesh": mesh_file,
            "record": f"{stem}.safetensors",
        }
        self._append(written)
        return written

    def _append(self, line: dict[str, Any]) -> None:
        """One log line, on disk before the next shape starts."""
        try:
            with self.log.open("a", encoding="utf-8") as log:
                log.write(_text(line))
                log.flush()
                os.fsync(log.fileno())
        except OSError as exc:
            raise write_error(self.log, exc) from None
        self.written += 1
        self.seconds += float(line.get("seconds", 0.0))
        index = line.get("index")
        if isinstance(index, int):
            self._in_order = self._in_order and index > self._last_index
            self._last_index = max(self._last_index, index)

    def close(self) -> None:
        """Leave the log in index order (a resumed run may have filled a gap)."""
        if self._in_order:
            return
        lines = [json_object(text) for text in self.log.read_text(encoding="utf-8").splitlines()]
        lines.sort(key=lambda line: line["index"])
        atomic_write_text(self.log, "".join(_text(line) for line in lines))


def _text(line: Mapping[str, Any]) -> str:
    return json.dumps(line, sort_keys=True) + "\n"
