"""The ``tracking`` artefact: the tracking benchmark over validation scenes (``method=oracle`` by default).

Topics: ``/tracking/summary`` (Scalars: SR, SPL, how episodes ended, with Wilson intervals) and
``/tracking/episodes`` (Scalars per episode, in env order); metadata ``gsplatvnm.tracking`` (envs, method, the
checkpoint); sidecars ``report.md`` and ``episodes.csv``.
"""

TOPICS = {"/tracking/summary": "gsplatvnm.Scalars", "/tracking/episodes": "gsplatvnm.Scalars"}
METADATA = "gsplatvnm.tracking"
