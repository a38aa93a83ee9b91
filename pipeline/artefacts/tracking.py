"""The ``tracking`` artefact: the tracking benchmark over validation scenes (``method=oracle`` by default).

Topics: ``/tracking/summary`` (Scalars: SR, SPL, how episodes ended, with Wilson intervals) and
``/tracking/episodes`` (Scalars per episode, in env order); metadata ``gsplatvnm.tracking`` (envs, method, end
classes); sidecars ``report.md`` and ``episodes.csv``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pipeline.io.mcap_io import McapWriter, timestamp
from pipeline.io.schemas import pb

TOPICS = {"/tracking/summary": "gsplatvnm.Scalars", "/tracking/episodes": "gsplatvnm.Scalars"}
METADATA = "gsplatvnm.tracking"

REPORT = "report.md"
EPISODES_CSV = "episodes.csv"


def write_tracking(w: McapWriter, summary: Mapping[str, float], episodes: Sequence[Mapping[str, float]],
                   report: Path, episodes_csv: Path, metadata: Mapping[str, Any]) -> None:
    """The benchmark: its summary, one Scalars per episode (in env order, stamped by position), the report and
    the per-episode CSV (sidecars) and metadata ``gsplatvnm.tracking`` (envs per episode, method, end classes)."""
    w.write("/tracking/summary", pb.Scalars(timestamp=timestamp(0), step=0, values=dict(summary)), 0)
    for i, values in enumerate(episodes):
        w.write("/tracking/episodes", pb.Scalars(timestamp=timestamp(i), step=i, values=dict(values)), i)
    w.add_sidecar(REPORT, report, "text/markdown")
    w.add_sidecar(EPISODES_CSV, episodes_csv, "text/csv")
    w.add_metadata(METADATA, metadata)
