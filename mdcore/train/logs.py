"""What a run logs: RUN/metrics.csv, RUN/loss.png and, if asked, TensorBoard events."""

from __future__ import annotations

import csv
import dataclasses
import io
from pathlib import Path

from mdcore.atomic import atomic_write, atomic_write_text, write_error
from mdcore.errors import MdError

METRICS = "metrics.csv"
LOSS_PLOT = "loss.png"
TENSORBOARD = "tensorboard"


@dataclasses.dataclass(frozen=True)
class LogRow:
    """One line of metrics.csv.

    :ivar step: optimisation steps done.
    :ivar loss: mean training loss over the steps since the previous row.
    :ivar lr: learning rate of the last of those steps.
    :ivar samples_per_s: global-batch samples per second over those steps.
    :ivar seconds: training seconds since the run began, over all its sessions.
    """

    step: int
    loss: float
    lr: float
    samples_per_s: float
    seconds: float

    def cells(self) -> list[str]:
        # losses with every float32 digit, so runs can be compared to 1e-7
        return [
            str(self.step),
            f"{self.loss:.9g}",
            f"{self.lr:.6g}",
            f"{self.samples_per_s:.2f}",
            f"{self.seconds:.2f}",
        ]


FIELDS = [f.name for f in dataclasses.fields(LogRow)]


def read_metrics(run: str | Path) -> list[LogRow]:
    """The rows of RUN/metrics.csv (none if it does not exist)."""
    path = Path(run) / METRICS
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [
            LogRow(int(r["step"]), *(float(r[k]) for k in FIELDS[1:])) for r in csv.DictReader(f)
        ]


def _csv_text(rows: list[LogRow], header: bool) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    if header:
        writer.writerow(FIELDS)
    writer.writerows(row.cells() for row in rows)
    return out.getvalue()


class MetricsLog:
    """Appends rows to RUN/metrics.csv (and TensorBoard); redraws RUN/loss.png on request.

    :param run: the run folder.
    :param step: the step training starts from: rows after it (logged by an interrupted
        session past its last checkpoint) are dropped, as the resumed run logs them again.
    :param tensorboard: also write TensorBoard event files to RUN/tensorboard.
    """

    def __init__(self, run: str | Path, step: int, *, tensorboard: bool = False) -> None:
        self.run = Path(run)
        self.path = self.run / METRICS
        kept = [row for row in read_metrics(run) if row.step <= step]
        atomic_write_text(self.path, _csv_text(kept, header=True))
        self.writer = summary_writer_class()(str(self.run / TENSORBOARD)) if tensorboard else None

    def append(self, row: LogRow) -> None:
        try:
            with open(self.path, "a", newline="") as f:
                f.write(_csv_text([row], header=False))
        except OSError as exc:
            raise write_error(self.path, exc) from None
        if self.writer is not None:
            for name in ("loss", "lr", "samples_per_s"):
                self.writer.add_scalar(f"train/{name}", getattr(row, name), row.step)

    def checkpointed(self) -> None:
        """Redraw loss.png and flush TensorBoard, as every checkpoint does."""
        plot_loss(self.run)
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def summary_writer_class() -> type:
    """torch's TensorBoard ``SummaryWriter``; :raises MdError: tensorboard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise MdError(
            "TensorBoard logging needs the tensorboard package: pip install "
            "meshdiffusion[tensorboard]"
        ) from None
    return SummaryWriter


def plot_loss(run: str | Path) -> None:
    """RUN/loss.png: the training loss of metrics.csv against the step, log scale."""
    # The Agg canvas itself, not pyplot: no global backend switched in the caller's process.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = read_metrics(run)
    figure = Figure(figsize=(6, 3.5), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.subplots()
    axes.plot([r.step for r in rows], [r.loss for r in rows], linewidth=1)
    axes.set_yscale("log")
    axes.set_xlabel("step")
    axes.set_ylabel("loss")
    axes.grid(alpha=0.3)
    figure.tight_layout()
    atomic_write(Path(run) / LOSS_PLOT, lambda tmp: figure.savefig(tmp, format="png"))
