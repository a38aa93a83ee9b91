"""The ``rollout`` artefact: closed-loop runs, one per episode, following its target image sequence.

Topics: ``/rollout/steps`` (RolloutStep per step), ``/rollout/outcome`` (RolloutOutcome per episode),
``/rollout/observation`` and ``/rollout/subgoal`` (jpeg, frame ids ``episode/<i>`` and ``episode/<i>/subgoal``),
``/rollout/summary`` (success rate, mean SPL, the success radius); with ``gsplatvnm-replan`` also
``/rollout/relocalization`` and ``/rollout/replan``. Metadata ``gsplatvnm.rollout``: env, method, success rule.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pipeline.io.mcap_io import McapReader, McapWriter, timestamp
from pipeline.io.schemas import pb

TOPICS = {
    "/rollout/outcome": "gsplatvnm.RolloutOutcome",
    "/rollout/summary": "gsplatvnm.Scalars",
}
METADATA = "gsplatvnm.rollout"


def write_summary(w: McapWriter, summary: Mapping[str, float], metadata: Mapping[str, Any]) -> None:
    """The run's summary (success rate, SPL, episodes, success radius) and metadata ``gsplatvnm.rollout`` (env,
    method, success rule, ..., then the summary's values)."""
    w.write("/rollout/summary", pb.Scalars(timestamp=timestamp(0), step=0, values=dict(summary)), 0)
    w.add_metadata(METADATA, {**metadata, **summary})


def read_outcomes(reader: McapReader) -> list[pb.RolloutOutcome]:
    """The RolloutOutcome messages of an open rollout artefact, in episode order."""
    return sorted(reader.read_all("/rollout/outcome", pb.RolloutOutcome), key=lambda o: o.episode)


def success_radius_of(reader: McapReader) -> float:
    """The success radius (m) the rollout used (``/rollout/summary``)."""
    return float(reader.first("/rollout/summary", pb.Scalars).values["success_radius_m"])
