"""The ``evaluate`` artefact: one (env, DB size, method) cell's per-episode rows and its summary.

Topics: ``/evaluate/rows`` (EvaluationRow per episode: success, SPL, PE and VF success, path, steps, storage),
``/evaluate/summary`` (Scalars: the means), ``/evaluate/episodes`` (each episode's start and goal) and
``/evaluate/trajectory`` (the robot's true driven path, ``ok`` = reached).
"""

from __future__ import annotations

from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb

TOPICS = {"/evaluate/rows": "gsplatvnm.EvaluationRow", "/evaluate/summary": "gsplatvnm.Scalars",
          "/evaluate/episodes": "gsplatvnm.Episode", "/evaluate/trajectory": "gsplatvnm.Plan"}


def read_rows(reader: McapReader) -> list[pb.EvaluationRow]:
    """The evaluation rows, in episode order as written."""
    return reader.read_all("/evaluate/rows", pb.EvaluationRow)
