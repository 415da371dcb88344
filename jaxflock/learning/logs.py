"""A training run's logs: the progress line, ``metrics.csv`` (one seed or
many), the learning curve, and the ``progress_fn`` hooks (brax's
convention: called after every iteration with that iteration's metrics),
TensorBoard among them."""

from __future__ import annotations

import csv
import math
import os

import numpy as np

from ..outputs import atomic_file, atomic_path

METRICS_FILE = "metrics.csv"
CURVE_FILE = "learning_curve.png"


def _fmt_seconds(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def progress_line(row: dict, total: int, seeds: int = 1) -> str:
    which = f" x {seeds} seeds" if seeds > 1 else ""
    mean = " (mean of seeds)" if seeds > 1 else ""
    return (
        f"steps {row['drone_steps']:,}/{total:,}{which} | {row['drone_steps_per_s']:,.0f} drone-steps/s | "
        f"mean reward {row['mean_reward']:.2f}{mean} | alive {row['alive_fraction']:.2f} | "
        f"left {_fmt_seconds(row['seconds_left'])}"
    )


class MetricsLog:
    """Appends rows to ``metrics.csv`` (the header from the first row).

    On resume, rows past ``resume_iteration`` (logged after the checkpoint
    that is resumed, so about to be logged again) are dropped first.
    """

    def __init__(self, path: str, resume: bool, resume_iteration: int | None = None):
        self.path = path
        self.fields: list[str] | None = None
        if resume and os.path.exists(path):
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            self.fields = rows[0] if rows else None
            if self.fields and resume_iteration is not None and "iteration" in self.fields:
                col = self.fields.index("iteration")
                kept = [r for r in rows[1:] if len(r) > col and _as_int(r[col]) <= resume_iteration]
                with atomic_file(path, newline="") as fh:
                    csv.writer(fh).writerows([self.fields] + kept)
        elif os.path.exists(path):
            os.remove(path)

    def write(self, row: dict):
        if self.fields is None:
            self.fields = list(row)
            with open(self.path, "w", newline="") as fh:
                csv.writer(fh).writerow(self.fields)
        with open(self.path, "a", newline="") as fh:
            csv.writer(fh).writerow([row.get(k, "") for k in self.fields])


def _as_int(text: str) -> float:
    try:
        return int(float(text))
    except ValueError:
        return math.inf


def plot_learning_curve(metrics_csv: str, out_png: str, title: str = ""):
    from ..viz import plot_learning_curve as plot

    with open(metrics_csv) as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return
    x = np.array([float(r["drone_steps"]) for r in rows])
    y = np.array([float(r["mean_reward"]) for r in rows])
    alive = np.array([float(r["alive_fraction"]) for r in rows])
    with atomic_path(out_png) as tmp:
        plot(x, y, alive, tmp, title)


class SeedTable:
    """``metrics.csv`` of a many-seed run: one row per iteration, the shared
    columns once and every metric once per seed (``mean_reward_seed3``)."""

    SHARED = ("iteration", "drone_steps", "seconds", "drone_steps_per_s", "seconds_left")

    def __init__(self, path: str, seeds: list[int], resume: bool, resume_iteration: int):
        self.seeds = seeds
        self.log = MetricsLog(path, resume, resume_iteration if resume else None)

    def row(self, rows_by_seed: list[list[dict]], i: int) -> dict:
        """Iteration ``i`` of a chunk as one row: shared columns once, metrics per seed."""
        row = {k: rows_by_seed[0][i][k] for k in self.SHARED}
        for s, rows in zip(self.seeds, rows_by_seed):
            row.update({f"{k}_seed{s}": v for k, v in rows[i].items() if k not in self.SHARED})
        return row

    def write(self, rows_by_seed: list[list[dict]]):
        for i in range(len(rows_by_seed[0])):
            self.log.write(self.row(rows_by_seed, i))

    def plot(self, out_png: str, title: str):
        from ..viz import plot_seed_curves

        with open(self.log.path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        if not rows:
            return
        x = np.array([float(r["drone_steps"]) for r in rows])
        reward = np.array([[float(r[f"mean_reward_seed{s}"]) for s in self.seeds] for r in rows])
        alive = np.array([[float(r[f"alive_fraction_seed{s}"]) for s in self.seeds] for r in rows])
        with atomic_path(out_png) as tmp:
            plot_seed_curves(x, reward, alive, tmp, title)


def check_progress_fn(progress_fn):
    """``progress_fn`` as given, or None; refused in one line unless callable."""
    if progress_fn is not None and not callable(progress_fn):
        raise ValueError(f"progress_fn must be a callable (step, metrics), got {type(progress_fn).__name__}")
    return progress_fn


class TensorBoardLog:
    """A ``progress_fn`` writing every numeric metric of each iteration as a
    TensorBoard scalar, against member drone-steps (tensorboardX)."""

    #: bookkeeping columns, not learning metrics
    SKIP = ("iteration", "drone_steps", "seconds_left")

    def __init__(self, logdir: str):
        try:
            from tensorboardX import SummaryWriter
        except ImportError as err:  # brax depends on it, so only a trimmed install lacks it
            raise ValueError('--tensorboard needs tensorboardX: pip install -e ".[tensorboard]"') from err
        if not isinstance(logdir, str) or not logdir:
            raise ValueError(f"tensorboard needs a directory name, got {logdir!r}")
        self.logdir = logdir
        self._writer_type = SummaryWriter
        self.writer = None  # made at the first row, so a refused run leaves no directory behind

    def __call__(self, step: int, metrics: dict) -> None:
        if self.writer is None:
            self.writer = self._writer_type(self.logdir)
        for name, value in metrics.items():
            if name not in self.SKIP and isinstance(value, (int, float)) and not isinstance(value, bool):
                self.writer.add_scalar(name, value, int(step))
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
