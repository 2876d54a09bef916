"""Run logs: every loss term, weight and learning rate to CSV (``metrics.csv``) and
TensorBoard (``tb/``). On resume the CSV is cut back to the checkpoint's step, so the
file reads as one uninterrupted run."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from finevln.core.io import atomic_write_text


class RunLogger:
    def __init__(self, run_dir: str | Path, enabled: bool = True, tensorboard: bool = True) -> None:
        self.run_dir = Path(run_dir)
        self.enabled = enabled
        self.csv_path = self.run_dir / "metrics.csv"
        self.eval_path = self.run_dir / "eval.csv"
        self._writer = None
        if enabled and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._writer = SummaryWriter(str(self.run_dir / "tb"))
            except ImportError:  # tensorboard is a dependency; stay usable without it
                self._writer = None

    def truncate(self, step: int) -> None:
        """Drop rows logged after ``step`` (work redone after a resume)."""
        if not self.enabled:
            return
        for path in (self.csv_path, self.eval_path):
            if not path.is_file():
                continue
            rows = list(csv.DictReader(path.open()))
            if not rows:
                continue
            kept = [r for r in rows if int(r["step"]) <= step]
            buf = io.StringIO()
            writer = csv.DictWriter(buf, fieldnames=list(rows[0].keys()))
            writer.writeheader()
            writer.writerows(kept)
            atomic_write_text(path, buf.getvalue())

    def _append(self, path: Path, row: dict[str, float | int]) -> None:
        new = not path.is_file() or path.stat().st_size == 0
        if not new:
            with path.open() as f:
                header = f.readline().strip().split(",")
            missing = [k for k in row if k not in header]
            if missing:
                raise ValueError(f"{path}: new columns {missing} after the header was written")
            row = {k: row.get(k, "") for k in header}
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row.keys()))
            if new:
                writer.writeheader()
            writer.writerow(row)
            f.flush()

    def log(self, step: int, values: dict[str, float], prefix: str = "train") -> None:
        if not self.enabled:
            return
        row = {"step": step, **{k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in values.items()}}
        self._append(self.csv_path if prefix == "train" else self.eval_path, row)
        if self._writer is not None:
            for k, v in values.items():
                self._writer.add_scalar(f"{prefix}/{k}", float(v), step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.flush()
            self._writer.close()
