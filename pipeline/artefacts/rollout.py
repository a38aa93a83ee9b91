"""The ``rollout`` artefact: closed-loop runs, one per episode, following its target image sequence.

Topics: ``/rollout/steps`` (RolloutStep per step), ``/rollout/outcome`` (RolloutOutcome per episode),
``/rollout/observation`` and ``/rollout/subgoal`` (jpeg, frame ids ``episode/<i>`` and ``episode/<i>/subgoal``),
``/rollout/summary`` (success rate, mean SPL, the success radius); with ``gsplatvnm-replan`` also
``/rollout/relocalization`` and ``/rollout/replan``. Metadata ``gsplatvnm.rollout``: env, method, success rule.
"""

from __future__ import annotations

from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb

TOPICS = {
    "/rollout/outcome": "gsplatvnm.RolloutOutcome",
    "/rollout/summary": "gsplatvnm.Scalars",
}
METADATA = "gsplatvnm.rollout"


def read_outcomes(reader: McapReader) -> list[pb.RolloutOutcome]:
    """The RolloutOutcome messages of an open rollout artefact, in episode order."""
    return sorted(reader.read_all("/rollout/outcome", pb.RolloutOutcome), key=lambda o: o.episode)


def success_radius_of(reader: McapReader) -> float:
    """The success radius (m) the rollout used (``/rollout/summary``)."""
    return float(reader.first("/rollout/summary", pb.Scalars).values["success_radius_m"])
