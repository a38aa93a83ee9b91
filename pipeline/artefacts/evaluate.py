"""The ``evaluate`` artefact: one (env, DB size, method) cell's per-episode rows and its summary.

Topics: ``/evaluate/rows`` (EvaluationRow per episode: success, SPL, PE and VF success, path, steps, storage),
``/evaluate/summary`` (Scalars: the means), ``/evaluate/episodes`` (each episode's start and goal) and
``/evaluate/trajectory`` (the robot's true driven path, ``ok`` = reached).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from pipeline.io.mcap_io import McapReader, McapWriter, timestamp
from pipeline.io.schemas import pb

TOPICS = {"/evaluate/rows": "gsplatvnm.EvaluationRow", "/evaluate/summary": "gsplatvnm.Scalars",
          "/evaluate/episodes": "gsplatvnm.Episode", "/evaluate/trajectory": "gsplatvnm.Plan"}


def write_cell(w: McapWriter, rows: Sequence[pb.EvaluationRow], episodes: Mapping[int, pb.Episode],
               driven: Mapping[int, Sequence[pb.Pose2D]], summary: Mapping[str, float]) -> None:
    """A cell: per row (episode) the row, the episode (when known) and the true driven path (``ok`` = reached),
    stamped ``episode`` seconds; then the summary."""
    for row in rows:
        t = row.episode * 1_000_000_000
        w.write("/evaluate/rows", row, t)
        if row.episode in episodes:
            w.write("/evaluate/episodes", episodes[row.episode], t)
        w.write("/evaluate/trajectory", pb.Plan(
            timestamp=timestamp(t), episode=row.episode, poses=list(driven.get(row.episode, [])),
            length_m=row.path_length_m, ok=row.success, reason=row.reason, method=row.method), t)
    w.write("/evaluate/summary", pb.Scalars(timestamp=timestamp(0), values=dict(summary)), 0)


def read_rows(reader: McapReader) -> list[pb.EvaluationRow]:
    """The evaluation rows, in episode order as written."""
    return reader.read_all("/evaluate/rows", pb.EvaluationRow)
