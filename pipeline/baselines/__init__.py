"""Baselines of the GSplatVNM comparison: NoMaD w/ ITG (image-based topological graph) and NoMaD w/o ITG."""

from __future__ import annotations

from pipeline.baselines.itg import (
    Itg,
    ItgConfig,
    ItgConfigError,
    ItgError,
    ItgInputError,
    build_itg,
    decode_graph,
    encode_graph,
    itg_from_bytes,
    itg_storage_bytes,
    itg_targets,
    locate,
    no_itg_targets,
    pair_distances,
)

__all__ = [
    "Itg",
    "ItgConfig",
    "ItgConfigError",
    "ItgError",
    "ItgInputError",
    "build_itg",
    "decode_graph",
    "encode_graph",
    "itg_from_bytes",
    "itg_storage_bytes",
    "itg_targets",
    "locate",
    "no_itg_targets",
    "pair_distances",
]
