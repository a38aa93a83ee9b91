"""Nested stage configs and their parameter keys: global keys, ``stage.lib.field`` keys, TOML tables,
``config_from_dict`` and ``pipeline params``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from pipeline.cli import main
from pipeline.config import (
    GLOBAL_KEYS,
    build_config,
    config_from_dict,
    config_to_dict,
    load_config_file,
    parameters,
)
from pipeline.core.graph import check_key, resolve
from pipeline.core.stage import iter_specs, load_stages
from pipeline.errors import ConfigError, UsageError

load_stages()


def test_a_qualified_key_reaches_a_nested_library_field() -> None:
    from pipeline.stages.rollout import RolloutConfig

    cfg, used = build_config(RolloutConfig, "rollout", {"rollout.navigator.mppi.horizon": "5",
                                                        "rollout.robot.radius": "0.2", "seed": "3"})
    assert cfg.navigator.mppi.horizon == 5 and cfg.robot.radius == 0.2 and cfg.seed == 3
    assert cfg.navigator.radius == 1 and cfg.navigator.mppi.num_samples == 512, "the rest keeps its defaults"
    assert used == {"rollout.navigator.mppi.horizon", "rollout.robot.radius", "seed"}


def test_a_global_key_sets_top_level_fields_only_and_a_qualified_one_wins() -> None:
    from pipeline.stages.splat import SplatStageConfig

    cfg, _ = build_config(SplatStageConfig, "splat", {"seed": "4", "splat.seed": "7"})
    assert cfg.seed == 7 and cfg.train.seed == 0, "train.seed is set by the stage from splat.seed"
    assert cfg.train_config().seed == 7


def test_a_bare_key_outside_the_global_ones_is_an_error_naming_its_spellings() -> None:
    with pytest.raises(UsageError, match=r"^iterations is not a global parameter; use .*splat\.train\.iterations"):
        resolve("splat", {"iterations": "10"})
    spellings = "use localize.search.batch_size or targets.itg.batch_size or vnm.train.batch_size$"
    with pytest.raises(UsageError, match=spellings):
        check_key("batch_size")
    with pytest.raises(UsageError, match="unknown parameter 'bogus'"):
        check_key("bogus")


def test_unknown_and_stage_set_qualified_keys_are_errors() -> None:
    with pytest.raises(UsageError, match="stage 'rollout' has no field 'navigator.nope'"):
        check_key("rollout.navigator.nope")
    with pytest.raises(UsageError, match="set by the stage 'rollout' itself"):
        check_key("rollout.navigator.seed")
    with pytest.raises(UsageError, match="no stage named 'nostage'"):
        check_key("nostage.x")
    check_key("log.image_topic")  # an alias
    check_key("rollout.navigator.mppi.lambda_")


def test_a_nested_value_is_checked_and_named() -> None:
    from pipeline.stages.rollout import RolloutConfig

    with pytest.raises(ConfigError, match=r"rollout\.navigator\.mppi\.horizon: 'x' is not a valid int"):
        build_config(RolloutConfig, "rollout", {"rollout.navigator.mppi.horizon": "x"})
    with pytest.raises(ConfigError, match=r"rollout\.navigator"):
        build_config(RolloutConfig, "rollout", {"rollout.navigator.selection": "best"})


def test_every_global_key_is_a_top_level_field_of_a_stage() -> None:
    fields = {f.name for spec in iter_specs() for f in dataclasses.fields(spec.config)}
    assert set(GLOBAL_KEYS) <= fields
    assert all(doc and "\n" not in doc for doc in GLOBAL_KEYS.values())


@pytest.mark.parametrize("spec", list(iter_specs()), ids=lambda s: s.name)
def test_every_parameter_has_a_doc_and_the_config_round_trips(spec) -> None:  # type: ignore[no-untyped-def]
    missing = [p.key for p in parameters(spec.config) if not p.doc]
    assert missing == [], f"{spec.name}: undocumented {missing}"
    cfg = spec.config()
    assert config_from_dict(spec.config, config_to_dict(cfg)) == cfg


def test_config_from_dict_rebuilds_nested_configs_and_rejects_unknown_fields() -> None:
    from pipeline.stages.localize import LocalizeConfig

    cfg, _ = build_config(LocalizeConfig, "localize", {"localize.search.n_trials": "48"})
    again = config_from_dict(LocalizeConfig, config_to_dict(cfg))
    assert again == cfg and again.search.n_trials == 48 and isinstance(again.search, type(cfg.search))
    with pytest.raises(ConfigError, match="no field 'nope'"):
        config_from_dict(LocalizeConfig, {"nope": 1})


def test_toml_tables_nest(tmp_path: Path) -> None:
    f = tmp_path / "p.toml"
    f.write_text('env = "tiny"\n[splat]\nseed = 2\n[splat.train]\niterations = 30\n[rollout]\nnavigator.radius = 2\n')
    assert load_config_file(f) == {"env": "tiny", "splat.seed": 2, "splat.train.iterations": 30,
                                   "rollout.navigator.radius": 2}


def test_the_stage_defaults_drive_the_libraries_as_before() -> None:
    """The defaults the stages ran with before their configs were nested (numbers must not change)."""
    from pipeline.artefacts.vnm import LoadedVnm
    from pipeline.stages.localize import LocalizeConfig
    from pipeline.stages.plan import PlanConfig
    from pipeline.stages.rollout import RolloutConfig, navigator_config
    from pipeline.stages.splat import SplatStageConfig
    from pipeline.stages.vnm import VnmStageConfig
    from pipeline.vnm.mppi import MPPIConfig
    from pipeline.vnm.navigate import NavigatorConfig

    vnm = LoadedVnm(model=None, metres_per_unit=0.2, checkpoint=Path("x"))  # type: ignore[arg-type]
    seed = 3 * 1_000_003 + 2 * 10_007
    assert navigator_config(RolloutConfig(seed=3), vnm, 2) == NavigatorConfig(
        radius=1, back_radius=None, close_threshold=3.0, num_samples=8, selection="first", metres_per_unit=0.2,
        waypoint_dt=0.5, controller="mppi", reach_threshold=3.0, reach_patience=2, lost_threshold=100.0,
        lost_patience=5, crop_aspect=None, advance_min_m=0.0, subgoal_offset=0, seed=seed,
        mppi=MPPIConfig(horizon=8, num_samples=512, dt=0.5, lambda_=0.02, seed=seed))
    t = SplatStageConfig().train_config()
    assert (t.iterations, t.sh_degree, t.cap_max, t.mcmc_grow_factor, t.eval_every, t.holdout_every) == (
        4000, 1, 200_000, 1.3, 500, 8)
    assert (t.sh_degree_interval, t.refine_start_iter, t.refine_stop_iter) == (1333, 500, 3200)
    assert SplatStageConfig().capacity.per_m2 == 1000.0
    v = VnmStageConfig().train
    assert (v.steps, v.batch_size, v.lr, v.warmup_steps, v.alpha, v.goal_mask_prob) == (2000, 32, 3e-4, 50, 1e-4, 0.5)
    assert LocalizeConfig().search.grid_spacing == 0.5
    p = PlanConfig().planner
    assert (p.spacing, p.snap_radius, p.proximity_weight, p.proximity_margin) == (0.5, 0.5, 2.0, 0.5)


def test_pipeline_params_prints_every_field_with_its_doc(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["params", "rollout"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if "rollout.navigator.radius " in ln)
    assert "int = 1" in line and "localisation window half-width" in line
    assert "rollout.navigator.mppi.horizon" in out and "rollout.robot.odom_noise_v" in out
    assert next(ln for ln in out.splitlines() if "rollout.width " in ln).endswith("[global: width]")
    assert "set by the stage" in next(ln for ln in out.splitlines() if "rollout.navigator.seed " in ln)
    assert main(["params"]) == 0
    out = capsys.readouterr().out
    assert all(f"  {k} " in out for k in GLOBAL_KEYS)
    assert main(["params", "nope"]) == 2
