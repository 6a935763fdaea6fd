"""secd_jax.config: the one key=value parser, shared by config overrides and `secd demos --set`."""

import pytest

from envs.demos import _parse_overrides
from secd_jax import config


@pytest.mark.parametrize("item,want", [
    ("a.b=3", ("a.b", 3)), ("--x=1e-4", ("x", 1e-4)), ("flag=true", ("flag", True)), ("n=null", ("n", None)),
    ("r=[1, 2]", ("r", [1, 2])), ("name=cup_place", ("name", "cup_place")), ("e=a=b", ("e", "a=b")),
])
def test_parse_override(item, want):
    assert config.parse_override(item) == want


def test_demos_set_uses_the_same_parser():
    # before, `--set` parsed `true` as the string 'true' while the config parser gave True
    assert _parse_overrides(["success_radius=0.03", "flag=true"]) == {"success_radius": 0.03, "flag": True}
    with pytest.raises(ValueError, match="--set 'bad' must look like key=value"):
        _parse_overrides(["bad"])


def test_bad_action_repr_is_named():
    with pytest.raises(ValueError, match="task.action_repr must be one of delta, setpoint"):
        config.apply_overrides(config.preset("quickstart"), ["task.action_repr=absolute"])


@pytest.mark.parametrize("value", ["-0.1", "3.0"])
def test_bad_demo_perturb_is_named(value):
    with pytest.raises(ValueError, match="task.demo_perturb"):
        config.apply_overrides(config.preset("quickstart"), [f"task.demo_perturb={value}"])


def test_demo_perturb_defaults_off_and_saved_configs_without_it_load():
    """A run saved before the field existed generated unperturbed demos: 0, today's default."""
    cfg = config.preset("cup_place")
    assert cfg.task.demo_perturb == 0.0
    d = config.to_dict(cfg)
    del d["task"]["demo_perturb"]
    assert config.from_dict(d).task.demo_perturb == 0.0
    on = config.apply_overrides(cfg, ["task.demo_perturb=0.05"])
    assert config.from_dict(config.to_dict(on)).task.demo_perturb == 0.05



def test_a_config_saved_without_demo_noise_regenerates_at_the_old_full_scale():
    """Runs saved before the field existed generated their demos at noise 1.0, not today's default 0.3
    (envs.demos.DEMO_NOISE): resuming one without its demos file must make the same data again."""
    from envs.demos import DEMO_NOISE

    d = config.to_dict(config.preset("cup_place"))
    assert d["task"]["demo_noise"] == DEMO_NOISE == 0.3
    del d["task"]["demo_noise"]
    assert config.from_dict(d).task.demo_noise == 1.0

def test_another_task_drops_the_base_configs_env_settings():
    """The default (quickstart) narrows Cup Place's start regions; `task.name=conveyor_cup` on top of it
    used to keep them and fail with "unknown config field(s) ['coaster_region', 'cup_region'] for
    'conveyor_cup'" although the user had set neither."""
    cfg = config.apply_overrides(config.preset("quickstart"), ["task.name=conveyor_cup"])
    assert cfg.task.name == "conveyor_cup" and cfg.task.env == () and cfg.task.num_demos == 64
    cfg = config.apply_overrides(config.preset("quickstart"), ["task.name=conveyor_cup", "task.env.belt_speed=0.3"])
    assert dict(cfg.task.env) == {"belt_speed": 0.3}
    cfg = config.apply_overrides(config.preset("quickstart"), ["task.env.belt_speed=0.3", "task.name=conveyor_cup"])
    assert dict(cfg.task.env) == {"belt_speed": 0.3}  # the user's own env setting stays, in either order
    same = config.apply_overrides(config.preset("quickstart"), ["task.name=cup_place"])
    assert same.task.env == config.preset("quickstart").task.env


def test_a_run_saved_before_set_point_actions_evaluates_with_increments():
    """Runs saved before task.action_repr existed were trained on the env's increments; reading their
    config with today's default ('setpoint') made `secd eval` of such a checkpoint score 0.00 instead of
    its 0.39 (measured on the quickstart's earlier checkpoint)."""
    saved = config.to_dict(config.preset("quickstart"))
    del saved["task"]["action_repr"]
    assert config.from_dict(saved).task.action_repr == "delta"
    assert config.from_dict(config.to_dict(config.preset("quickstart"))).task.action_repr == "setpoint"


def test_configs_saved_before_the_shared_backbone_fields_load(data_dir):
    """Every family's config now inherits horizon / n_obs_steps / network from `BackboneFields`, which moves
    them first in `to_dict`; a config.json saved with the old field order reads back field by field."""
    import json

    from secd_jax import experiment
    from secd_jax.policies import base, registry

    saved = json.loads((data_dir / "config_old_layout.json").read_text())
    assert list(saved["policies"]["secd"])[:2] == ["variant", "horizon"]  # the old order
    assert set(registry.POLICY_NAMES) - set(saved["policies"]) == {"idp", "mip"}  # families added after that layout
    for name, d in saved["policies"].items():
        cfg = config.from_dict(d)
        assert isinstance(cfg, registry.family(name).config_cls)
        now = config.to_dict(cfg)
        assert {k: now[k] for k in d} == d  # same values; only the order differs
        added = {k: now[k] for k in set(now) - set(d)}  # fields added since that layout read as their defaults
        assert added == {k: v for k, v in config.to_dict(type(cfg)()).items() if k in added}
        held = base.backbone_fields(cfg)
        assert (held["horizon"], held["n_obs_steps"], held["network"].down_dims) == (8, 3, (16, 32))
    old = saved["experiment"]
    cfg = config.from_dict(old)
    assert experiment.resume_differences(old, config.to_dict(cfg)) == []
    assert list(config.to_dict(cfg.policy))[:4] == ["horizon", "n_obs_steps", "network", "variant"]  # the new order


def test_backbone_overrides_have_one_definition():
    """`policy.horizon` / `policy.n_obs_steps` / `policy.network.*` reach a distilled method's teacher; any
    other missing key of a distilled config is still unknown."""
    from secd_jax.policies import base

    assert base.BACKBONE_FIELDS == ("horizon", "n_obs_steps", "network")
    for name in ("cp", "onedp"):
        cfg = config.apply_overrides(config.preset("quickstart"), [f"policy_name={name}", "policy.horizon=8",
                                                                   "policy.network.embed_dim=8"])
        assert isinstance(cfg.policy, base.Distilled) and base.backbone_config(cfg.policy) is cfg.policy.teacher
        assert (cfg.policy.teacher.horizon, cfg.policy.teacher.network.embed_dim) == (8, 8)
        with pytest.raises(ValueError, match="unknown config key 'policy.sampler2'"):
            config.apply_overrides(cfg, ["policy.sampler2=1"])


def test_paper_size_presets_carry_the_recipe_measured_on_the_gpu():
    """The recipes of experiments/results/cup_place_lambda_gpu_h100.json and
    conveyor_cup_3seeds_gpu_h100.json: the paper's network and batch, 1000 evaluation episodes, and a
    checkpoint at every evaluation (best.npz is then the best evaluated policy: the runs peak early)."""
    cup, conveyor = config.preset("cup_place"), config.preset("conveyor_cup")
    for cfg in (cup, conveyor):
        assert cfg.task.demos is None and cfg.train.lr == 1e-4 and cfg.eval.num_episodes == 1000
        assert cfg.policy.network.down_dims == (256, 512, 1024) and cfg.train.batch_size == 100
        assert cfg.run.checkpoint_every == cfg.run.eval_every and cfg.policy_name == "secd" and cfg.policy.variant == "D"
    assert cup.task.num_demos == 2500 and cup.train.steps == 8000
    assert cup.run.eval_every * cup.train.steps_per_iter == 1000
    assert (cup.policy.lambda_clock, cup.policy.lambda_curve, cup.policy.latent_scale) == (0.1, 0.1, 0.0)
    assert conveyor.task.num_demos == 1000 and conveyor.train.steps == 5000
    assert conveyor.run.eval_every * conveyor.train.steps_per_iter == 2500
    assert (conveyor.policy.lambda_clock, conveyor.policy.lambda_curve, conveyor.policy.latent_scale) == (1.0, 1.0, 1.0)
    # cup_place_3seeds_gpu_h200.json: the default-initialised curve head (0.998 against 0.923 with the zero
    # head); conveyor_cup's 0.975 was measured with the paper's zero head and keeps it.
    assert cup.policy.curve_head_init == "default" and conveyor.policy.curve_head_init == "zero"


def test_a_preset_gives_another_method_its_own_recipe_and_the_user_still_wins():
    """DP on cup_place trains 25000 steps (cup_place_3seeds_gpu_h200.json: 0.995 there, 0.76 at the
    SECD recipe's 8000), evaluated every 2500; `train.steps=` from the user overrides it, and neither the
    preset's own family nor another preset picks the recipe up."""
    dp = config.from_preset("cup_place", ["policy_name=dp"])
    assert dp.policy_name == "dp" and dp.train.steps == 25000
    assert dp.run.eval_every * dp.train.steps_per_iter == 2500 == dp.run.checkpoint_every * dp.train.steps_per_iter
    assert config.from_preset("cup_place", ["policy_name=dp", "train.steps=300"]).train.steps == 300
    assert config.from_preset("cup_place", ["train.steps=300", "policy_name=dp"]).train.steps == 300
    assert config.from_preset("cup_place", ["policy_name=dp", "policy_name=secd"]).train.steps == 8000
    assert config.from_preset("cup_place", []) == config.preset("cup_place")
    assert config.from_preset("quickstart", ["policy_name=dp"]).train.steps == config.preset("quickstart").train.steps
    # the conveyor's diffusion families too (DP 0.61 and EDM 0.74 at the SECD recipe's 5000, still rising)
    for family in ("dp", "edm"):
        for name in ("cup_place", "conveyor_cup"):
            assert config.from_preset(name, [f"policy_name={family}"]).train.steps == 25000, (name, family)
    assert config.from_preset("conveyor_cup", ["policy_name=flow"]).train.steps == 5000
    assert config.from_preset("conveyor_cup", ["policy_name=cp"]).train.steps == 5000  # the teacher trained long
    with pytest.raises(ValueError, match="key=value"):
        config.from_preset("cup_place", ["policy_name"])
