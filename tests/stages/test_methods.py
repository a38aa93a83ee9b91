"""The method registry: a plugin's method runs through the targets stage, its name and map bytes travel in the
artefact, and an unknown method is one clear error."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from pipeline.artefacts.targets import read_info, read_targets
from pipeline.cli import main
from pipeline.io.mcap_io import McapReader
from pipeline.methods import _REGISTRY, get_method, method_names, paper_methods
from tests.conftest import show_manifest

TINY = ["-p", "env=tiny", "-p", "trials=2", "-p", "width=64", "-p", "height=36", "-p", "episodes.min_geodesic=1.5"]


def test_builtin_registry() -> None:
    assert method_names() == ("gsplatvnm", "itg", "no-itg", "oracle", "splat-oracle", "gsplatvnm-replan")
    assert paper_methods() == ("gsplatvnm", "itg", "no-itg", "oracle")
    assert get_method("oracle").world_targets and not get_method("gsplatvnm").world_targets
    assert get_method("gsplatvnm-replan").replans and not get_method("gsplatvnm").replans
    for name in method_names():
        b = get_method(name).builder()
        assert callable(b.deps) and callable(b.build), name


def test_a_plugin_method_runs_through_targets(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A plugin registers a method whose builder is its own module (reversed oracle views: a real, different
    sequence); the targets artefact carries the plugin's method name and the builder's storage bytes, and the
    stage's key covers the plugin's builder."""
    (tmp_path / "rev_method.py").write_text(textwrap.dedent('''
        from pipeline.methods import Method, register_method
        from pipeline.methods import oracle

        register_method(Method("oracle-reversed", "rev_method", "oracle views, farthest first", world_targets=True))
        deps = oracle.deps


        def build(ctx, cfg, w, episodes, goal_images, advance):
            from pipeline.artefacts.scene import load_scene
            from pipeline.sim.render import Renderer

            scene = load_scene(ctx.input("scene"))
            renderer = Renderer(scene, cfg.camera())

            def render(poses):
                return [renderer.render_pose(*map(float, p)).rgb for p in poses[::-1]]

            oracle.shortest_path_targets(cfg, w, episodes, goal_images, advance, scene, render)
            return 7
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("GSPLATVNM_PLUGINS", "rev_method")
    monkeypatch.setitem(_REGISTRY, "oracle-reversed", _REGISTRY["oracle"])  # removed again after the test
    cache = tmp_path / "c"
    args = [*TINY, "-p", "method=oracle-reversed"]
    assert main(["run", "targets", *args, "--cache", str(cache)]) == 0
    assert main(["run", "targets", *TINY, "-p", "method=oracle", "--cache", str(cache)]) == 0
    man = show_manifest("targets", cache, args, capsys)
    code = man["components"]["code"]
    assert "rev_method" in code and "pipeline.methods.oracle" in code and "pipeline.methods.gsplatvnm" not in code
    with McapReader(Path(man["artefact"])) as r:
        info, rev = read_info(r), read_targets(r)
    with McapReader(Path(show_manifest("targets", cache, [*TINY, "-p", "method=oracle"], capsys)["artefact"])) as r:
        ora, ora_info = read_targets(r), read_info(r)
    assert info.method == "oracle-reversed" and info.storage_bytes == 7
    assert ora_info.method == "oracle" and ora_info.storage_bytes == 0
    for e, seq in ora.items():
        m = len(seq.images) - 1  # the goal image stays last
        assert (rev[e].images[:m] == seq.images[:m][::-1]).all() and (rev[e].images[m] == seq.images[m]).all()


def test_unknown_method_is_one_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "targets", *TINY, "-p", "method=nope", "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "method: 'nope' is not one of gsplatvnm, itg" in err and err.count("\n") == 1

