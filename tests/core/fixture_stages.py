"""Small real stages used by the foundation tests (registered through GSPLATVNM_PLUGINS / --plugin).

They write and read real MCAP artefacts through the same code paths as the production stages.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError
from pipeline.io.mcap_io import McapReader, timestamp
from pipeline.io.schemas import pb

VALUES = {"/fx/values": "gsplatvnm.Scalars"}


def _note(log: str, line: str) -> None:
    if log:
        with open(log, "a") as f:
            f.write(f"{line} {os.getpid()}\n")


@dataclass(frozen=True)
class SourceConfig:
    n: int = 3
    value: float = 1.0
    log: str = ""
    hold: str = ""  # while this file exists, the stage waits after writing half its output

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ConfigError(f"fx_source.n: must be >= 1, got {self.n}")


@stage("fx_source", config=SourceConfig, topics=VALUES, description="fixture: n scalar messages")
def fx_source(ctx: StageContext, cfg: SourceConfig) -> None:
    _note(cfg.log, "start fx_source")
    with ctx.writer() as w:
        for i in range(cfg.n):
            w.write("/fx/values", pb.Scalars(timestamp=timestamp(i), step=i, values={"v": cfg.value * i}), i)
            if cfg.hold and i == cfg.n // 2:
                w._f.flush()  # a half-written file on disk, as a crash would leave it
                _note(cfg.log, "holding")
                while Path(cfg.hold).exists():
                    time.sleep(0.05)
    _note(cfg.log, "finish fx_source")


@dataclass(frozen=True)
class SumConfig:
    scale: float = 1.0
    log: str = ""


@stage("fx_sum", config=SumConfig, deps={"src": "fx_source"}, topics={"/fx/sum": "gsplatvnm.Scalars"},
       description="fixture: sum of fx_source's values")
def fx_sum(ctx: StageContext, cfg: SumConfig) -> None:
    _note(cfg.log, "start fx_sum")
    with ctx.open_input("src") as r:
        total = sum(m.values["v"] for m in r.read_all("/fx/values", pb.Scalars))
    with ctx.writer() as w:
        w.write("/fx/sum", pb.Scalars(timestamp=timestamp(0), values={"sum": cfg.scale * total}), 0)
    _note(cfg.log, "finish fx_sum")


@dataclass(frozen=True)
class IngestConfig:
    path: str = ""


@stage("fx_ingest", config=IngestConfig, topics={"/fx/count": "gsplatvnm.Scalars"},
       description="fixture: validate and count an external MCAP")
def fx_ingest(ctx: StageContext, cfg: IngestConfig) -> None:
    with McapReader(Path(cfg.path), VALUES) as r:
        n = len(r.read_all("/fx/values", pb.Scalars))
    with ctx.writer() as w:
        w.write("/fx/count", pb.Scalars(timestamp=timestamp(0), values={"n": float(n)}), 0)


@dataclass(frozen=True)
class FailConfig:
    fail: bool = True


@stage("fx_fail", config=FailConfig, topics={"/fx/values": "gsplatvnm.Scalars"},
       description="fixture: fails after writing part of its output")
def fx_fail(ctx: StageContext, cfg: FailConfig) -> None:
    with ctx.writer() as w:
        w.write("/fx/values", pb.Scalars(timestamp=timestamp(0), values={"v": 1.0}), 0)
    (ctx.out_dir / "partial.bin").write_bytes(b"x" * 100)
    if cfg.fail:
        raise RuntimeError("deliberate failure")


@dataclass(frozen=True)
class PairConfig:
    pass


@stage("fx_pair", config=PairConfig, deps={"a": "fx_fail", "b": "fx_source"},
       topics={"/fx/values": "gsplatvnm.Scalars"}, description="fixture: joins two independent branches")
def fx_pair(ctx: StageContext, cfg: PairConfig) -> None:
    with ctx.writer() as w:
        for name in ("a", "b"):
            with ctx.open_input(name) as r:
                for t, m in r.messages("/fx/values"):
                    w.write("/fx/values", m, t)


@dataclass(frozen=True)
class ChainConfig:
    depth: int = 0
    loop: bool = False
    note: str = ""  # operational: not part of the key


def _chain_deps(cfg: ChainConfig) -> dict[str, Dep]:
    if cfg.loop:  # the same stage with the same config: a cycle
        return {"prev": Dep("fx_chain", {})}
    return {"prev": Dep("fx_chain", {"fx_chain.depth": str(cfg.depth - 1)})} if cfg.depth > 0 else {}


@stage("fx_chain", config=ChainConfig, deps=_chain_deps, topics={"/fx/values": "gsplatvnm.Scalars"},
       operational=("note",),
       description="fixture: depends on itself with depth - 1 (as a DAgger round on the previous round)")
def fx_chain(ctx: StageContext, cfg: ChainConfig) -> None:
    total = float(cfg.depth)
    if "prev" in ctx.inputs:
        with ctx.open_input("prev") as r:
            total += sum(m.values["v"] for _, m in r.messages("/fx/values"))
    with ctx.writer() as w:
        w.write("/fx/values", pb.Scalars(timestamp=timestamp(0), values={"v": total}), 0)


@dataclass(frozen=True)
class CellsConfig:
    cells: int = 2


@stage("fx_cells", config=CellsConfig,
       deps=lambda cfg: {f"cell{i}": Dep("fx_sum", {"fx_source.n": str(i + 2)}) for i in range(cfg.cells)},
       topics={"/fx/values": "gsplatvnm.Scalars"}, description="fixture: a sweep of fx_sum cells")
def fx_cells(ctx: StageContext, cfg: CellsConfig) -> None:
    with ctx.writer() as w:
        for i in range(cfg.cells):
            with ctx.open_input(f"cell{i}") as r:
                total = r.first("/fx/sum", pb.Scalars).values["sum"]
            w.write("/fx/values", pb.Scalars(timestamp=timestamp(i), step=i, values={"v": total}), i)
