"""A training run's metrics.csv: one row per iteration or round, appended as it finishes."""

from __future__ import annotations

import csv
from pathlib import Path


def append_metrics_row(path: Path, row: dict) -> None:
    """Append ``row``; a new file takes its keys as the header. An existing file keeps its columns:
    a run resumed with other flags leaves a new column out and fills a missing one blank, so every
    row stays under the header that names it. A writer whose rows can lack keys (SAC before its
    updates start) must give them blank, or the first row's header would leave them out."""
    new = not path.exists()
    if new:
        fields = list(row)
    else:
        with open(path, newline="") as f:
            fields = next(csv.reader(f))
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fields, restval="", extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)
