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


def test_a_run_saved_before_set_point_actions_evaluates_with_increments():
    """Runs saved before task.action_repr existed were trained on the env's increments; reading their
    config with today's default ('setpoint') made `secd eval` of such a checkpoint score 0.00 instead of
    its 0.39 (measured on the quickstart's earlier checkpoint)."""
    saved = config.to_dict(config.preset("quickstart"))
    del saved["task"]["action_repr"]
    assert config.from_dict(saved).task.action_repr == "delta"
    assert config.from_dict(config.to_dict(config.preset("quickstart"))).task.action_repr == "setpoint"
