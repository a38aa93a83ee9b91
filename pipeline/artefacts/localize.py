"""The ``localize`` artefact: each episode's start and goal pose found in the splat (GSplatVNM eq. 2).

Topics: ``/localize/estimates`` (PoseEstimate per episode and role: the estimate in the splat frame, the truth
in the world, the errors and PE success), ``/localize/render`` (the splat's render at the estimate, frame id
``episode/<i>/<role>``).
"""

from __future__ import annotations

from pipeline.io.mcap_io import McapReader
from pipeline.io.schemas import pb

TOPICS = {"/localize/estimates": "gsplatvnm.PoseEstimate"}


def read_estimates(reader: McapReader, topic: str = "/localize/estimates") -> dict[tuple[int, str], pb.PoseEstimate]:
    """``{(episode, role): PoseEstimate}`` of a localize artefact (or of a targets artefact's
    ``/targets/localization``)."""
    return {(m.episode, m.role): m for m in reader.read_all(topic, pb.PoseEstimate)}
