"""The ``localize`` artefact: each episode's start and goal pose found in the splat (GSplatVNM eq. 2).

Topics: ``/localize/estimates`` (PoseEstimate per episode and role: the estimate in the splat frame, the truth
in the world, the errors and PE success), ``/localize/render`` (the splat's render at the estimate, frame id
``episode/<i>/<role>``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from pipeline.io import messages as fx
from pipeline.io.mcap_io import McapReader, McapWriter, timestamp
from pipeline.io.schemas import pb

TOPICS = {"/localize/estimates": "gsplatvnm.PoseEstimate"}


def write_estimate(w: McapWriter, k: int, est: pb.PoseEstimate, render: NDArray[np.uint8]) -> None:
    """Query ``k``'s estimate (stamped ``k`` seconds) and the splat's render at it (PNG)."""
    t = k * 1_000_000_000
    est.timestamp.CopyFrom(timestamp(t))
    w.write("/localize/estimates", est, t)
    w.write("/localize/render", fx.compressed_image(fx.encode_png(render), "png", t,
                                                    f"episode/{est.episode}/{est.role}"), t)


def read_estimates(reader: McapReader, topic: str = "/localize/estimates") -> dict[tuple[int, str], pb.PoseEstimate]:
    """``{(episode, role): PoseEstimate}`` of a localize artefact (or of a targets artefact's
    ``/targets/localization``)."""
    return {(m.episode, m.role): m for m in reader.read_all(topic, pb.PoseEstimate)}
