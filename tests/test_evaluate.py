"""Closed-loop evaluator: cadence, delay semantics, termination, Wilson intervals, expert parity."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from secd_jax import evaluate, stats
from envs.base import State


@dataclasses.dataclass(frozen=True)
class _Cfg:
    episode_length: int = 40
    ctrl_dt: float = 0.05  # 20 Hz, as the gripper tasks: what eval.latency_ms is converted at


class CounterEnv:
    """A 1-D integrator: obs = [position, step]; success once position >= goal (info flags like the envs)."""

    config = _Cfg()
    action_size = 1

    def __init__(self, goal=5.0):
        self.goal = goal

    def reset(self, key):
        x = jax.random.uniform(key, (), minval=0.0, maxval=1.0)
        info = {"step": jnp.zeros((), jnp.int32), "success": jnp.array(False)}
        return State(data=None, obs=jnp.stack([x, 0.0]), reward=jnp.zeros(()), done=jnp.array(False), metrics={}, info=info)

    def step(self, state, action):
        x = state.obs[0] + action[0]
        step = state.info["step"] + 1
        success = state.info["success"] | (x >= self.goal)
        info = {"step": step, "success": success}
        done = success | (step >= self.config.episode_length)
        return State(data=None, obs=jnp.stack([x, step.astype(jnp.float32)]), reward=success.astype(jnp.float32),
                     done=done, metrics={}, info=info)

    def mocap_pos(self, state):
        return jnp.zeros((0, 3))


def _chunk_planner(speed):
    """Plans a chunk whose command h encodes the newest observed step (to check timing) and moves `speed`."""

    def plan(params, history, state, key):
        newest_step = history[-1, 1]
        chunk = jnp.stack([jnp.full(16, speed), newest_step + jnp.arange(16.0)], axis=-1)[:, :1] * 1.0
        return chunk, jnp.linspace(0, 1, 16)

    plan.horizon, plan.n_obs_steps = 16, 2
    return plan


def test_exactly_one_plan_per_eight_steps_and_time_limit():
    env = CounterEnv(goal=1e9)  # never succeeds: runs to the time limit
    rollout = evaluate.make_rollout(env, _chunk_planner(0.01), evaluate.EvalConfig(num_episodes=3))
    res = jax.device_get(rollout(None, evaluate.episode_keys(evaluate.EvalConfig(num_episodes=3))))
    np.testing.assert_array_equal(res["length"], 40)
    np.testing.assert_array_equal(res["policy_calls"], 5)  # 40 steps / 8
    assert res["phi"].shape == (3, 5, 16)
    assert not res["success"].any()


def test_episode_ends_on_success_and_freezes():
    env = CounterEnv(goal=3.0)
    cfg = evaluate.EvalConfig(num_episodes=4)
    res = jax.device_get(evaluate.make_rollout(env, _chunk_planner(0.25), cfg)(None, evaluate.episode_keys(cfg)))
    assert res["success"].all()
    # x0 in [0, 1), +0.25 per step: success after ceil((3 - x0) / 0.25) steps, at most 12
    assert (res["length"] <= 12).all() and (res["length"] >= 8).all()
    np.testing.assert_array_equal(res["policy_calls"], np.ceil(res["length"] / 8))


def _timing_planner():
    """Chunk commands are 'now + index' in steps, so each executed command reveals its plan's timing."""

    def plan(params, history, state, key):
        newest = history[-1, 1]  # step index of the newest observation in the history the planner saw
        return (newest + jnp.arange(16.0))[:, None], jnp.zeros(16)

    plan.horizon, plan.n_obs_steps = 16, 2
    return plan


class RecorderEnv(CounterEnv):
    """obs[0] accumulates nothing; info['err'] accumulates |command - (current step + 1)| for the timing test."""

    def reset(self, key):
        s = super().reset(key)
        s.info["err"] = jnp.zeros(())
        return s

    def step(self, state, action):
        step = state.info["step"]
        nxt = super().step(state, jnp.zeros(1))
        nxt.info["err"] = state.info["err"] + jnp.abs(action[0] - (step + 1.0))
        return nxt


@pytest.mark.parametrize("delay", [0, 3])
def test_inference_delay_executes_the_commands_meant_for_now(delay):
    # With the plan index start = 1 (newest obs) and delay d, the command executed at step t must be the
    # one planned for step t + 1 - 1 = t relative to an observation taken d steps earlier.
    env = RecorderEnv(goal=1e9)
    cfg = evaluate.EvalConfig(num_episodes=2, inference_delay=delay)
    rollout = evaluate.make_rollout(env, _timing_planner(), cfg, info_keys=("err",))
    final = jax.device_get(rollout(None, evaluate.episode_keys(cfg)))
    assert final["policy_calls"].tolist() == [5, 5]
    # executed at step t: planned from the obs of step t - d, plan index 1 + d (+ j within the chunk), so it
    # equals t + 1 exactly; only the first chunk (history = repeated first frame) is off by d per step.
    np.testing.assert_allclose(final["err"], 8 * delay)


def test_delay_too_long_is_rejected():
    with pytest.raises(ValueError, match="inference_delay"):
        evaluate.make_rollout(CounterEnv(), _chunk_planner(0.1), evaluate.EvalConfig(inference_delay=8))


@pytest.mark.parametrize("latency_ms,delay", [(0.0, 0), (50.0, 1), (120.0, 3)])
def test_a_latency_runs_the_rollout_of_the_equivalent_inference_delay(latency_ms, delay):
    env = RecorderEnv(goal=1e9)
    by_latency = evaluate.EvalConfig(num_episodes=3, latency_ms=latency_ms)
    by_delay = evaluate.EvalConfig(num_episodes=3, inference_delay=delay)
    r_lat = evaluate.make_rollout(env, _timing_planner(), by_latency, info_keys=("err",))
    r_del = evaluate.make_rollout(env, _timing_planner(), by_delay, info_keys=("err",))
    assert r_lat.delay == {"inference_delay": delay, "latency": {"latency_ms": latency_ms, "control_period_ms": 50.0}}
    assert r_del.delay == {"inference_delay": delay}
    a = jax.device_get(r_lat(None, evaluate.episode_keys(by_latency)))
    b = jax.device_get(r_del(None, evaluate.episode_keys(by_delay)))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_allclose(a["err"], 8 * delay)  # the timing test above: the delay really is `delay` steps
    assert evaluate.over_seeds(r_lat).delay == r_lat.delay  # what evaluate_seeds writes into every summary


def test_a_latency_model_prices_the_planners_method():
    env = RecorderEnv(goal=1e9)
    plan = _timing_planner()
    cfg = evaluate.EvalConfig(num_episodes=2, latency_model="paper_robot")
    with pytest.raises(ValueError, match="needs the policy's method name"):
        evaluate.make_rollout(env, plan, cfg)
    plan.method, plan.nfe = "dp-ddim16", 16
    rollout = evaluate.make_rollout(env, plan, cfg, info_keys=("err",))
    assert rollout.delay["inference_delay"] == 6 and rollout.delay["latency"]["latency_ms"] == 252
    res = jax.device_get(rollout(None, evaluate.episode_keys(cfg)))
    np.testing.assert_allclose(res["err"], 8 * 6)
    cfg_far = evaluate.EvalConfig(latency_ms=400.0)  # 8 steps: 1 + 8 + 8 > 16
    with pytest.raises(ValueError, match=r"latency 400 ms = inference delay 8 .* horizon 16"):
        evaluate.make_rollout(env, _timing_planner(), cfg_far)


def test_planner_without_a_clock_runs_and_returns_no_phi():
    """Families without an execution clock (DP, flow, ...) plan (chunk, None): no phi in the results."""
    env = CounterEnv(goal=1e9)
    base = _chunk_planner(0.5)

    def plan(params, history, state, key):
        return base(params, history, state, key)[0], None

    plan.horizon, plan.n_obs_steps = 16, 2
    res = evaluate.make_rollout(env, plan, evaluate.EvalConfig(num_episodes=3))(None, evaluate.episode_keys(evaluate.EvalConfig(num_episodes=3)))
    assert "phi" not in res and res["length"].tolist() == [40, 40, 40]


@pytest.mark.parametrize("n_execute", [1, 8])
def test_expert_planner_is_stepped_every_control_step_for_any_n_execute(n_execute):
    """The closed-loop expert sees the state at every step: it stops exactly at the goal it aims for,
    whatever n_execute (a chunked expert would overshoot by up to n_execute - 1 steps)."""
    env = CounterEnv(goal=1e9)
    calls = []

    def expert(state, key):
        calls.append(1)
        return jnp.where(state.obs[0] < 3.0, 1.0, 0.0)[None]  # walk to x = 3, then hold

    cfg = evaluate.EvalConfig(num_episodes=4, n_execute=n_execute)
    res = jax.device_get(evaluate.make_rollout(env, evaluate.expert_planner(expert), cfg)(None, evaluate.episode_keys(cfg)))
    assert np.all(res["obs_max"][:, 0] < 4.0), res["obs_max"]  # never more than one step past 3
    assert np.all(res["obs_max"][:, 0] >= 3.0)
    assert res["length"].tolist() == [40] * 4


def test_label_fn_records_the_executed_actions_and_labels_of_the_state_before_each_step():
    """label_fn sees the state an action is chosen in (not the next one), the labels ride along without
    changing the trajectory, and the rows stop at the episode's length."""
    env = CounterEnv(goal=3.0)  # x0 in [0, 1) + 0.25 per step: success after 9-12 steps
    cfg = evaluate.EvalConfig(num_episodes=3)
    keys = evaluate.episode_keys(cfg)
    plain = jax.device_get(evaluate.make_rollout(env, _chunk_planner(0.25), cfg)(None, keys))
    res = jax.device_get(evaluate.make_rollout(env, _chunk_planner(0.25), cfg, label_fn=lambda s: s.obs[:1] * 10.0)(None, keys))
    np.testing.assert_array_equal(res["length"], plain["length"])
    T = res["actions"].shape[1]
    assert res["labels"].shape == (3, T, 1) and T == env.config.episode_length  # rows past an end: not steps
    x0 = jax.device_get(jax.vmap(lambda k: env.reset(jax.random.split(k)[0]).obs[0])(keys))
    for e, n in enumerate(res["length"]):
        np.testing.assert_allclose(res["actions"][e, :n, 0], 0.25)
        np.testing.assert_allclose(res["labels"][e, :n, 0], 10.0 * (x0[e] + 0.25 * np.arange(n)), rtol=1e-5)


def test_label_fn_is_refused_for_a_host_simulated_env():
    class HostEnv(CounterEnv):
        def make_rollout(self, planner, cfg, **kwargs):
            raise AssertionError("must not be reached")

    with pytest.raises(ValueError, match="label_fn needs an MJX rollout"):
        evaluate.make_rollout(HostEnv(), _chunk_planner(0.25), evaluate.EvalConfig(), label_fn=lambda s: s.obs[:1])


def test_rollout_records_the_range_of_observations_and_the_report_flags_excursions():
    env = CounterEnv(goal=1e9)
    cfg = evaluate.EvalConfig(num_episodes=2)
    res = jax.device_get(evaluate.make_rollout(env, _chunk_planner(0.25), cfg)(None, evaluate.episode_keys(cfg)))
    # position x0 + 0.25 t over 40 steps; step counter 0..40
    np.testing.assert_allclose(res["obs_max"][:, 0] - res["obs_min"][:, 0], 10.0, atol=1e-5)
    np.testing.assert_allclose(res["obs_max"][:, 1], 40.0)
    from secd_jax import normalizer

    norm = normalizer.fit(np.array([[0.0, 0.0], [20.0, 40.0]]))  # trained on x in [0, 20], steps [0, 40]
    rep = stats.obs_range_report(res["obs_min"], res["obs_max"], norm, ["x", "step"])
    assert rep["episodes_outside_any"] == 0.0 and rep["per_dim"]["step"]["max_abs"] == pytest.approx(1.0)
    narrow = normalizer.fit(np.array([[0.0, 0.0], [5.0, 40.0]]))  # x beyond 5 was never seen
    rep = stats.obs_range_report(res["obs_min"], res["obs_max"], narrow, ["x", "step"])
    assert rep["worst"] == "x" and rep["episodes_outside_any"] == 1.0 and rep["worst_max_abs"] > 2.9


class BlowUpEnv(CounterEnv):
    """CounterEnv whose world blows up (NaN observation, episode over) once x passes `blow_at`, as an
    MJX env's nan_guard ends an episode whose state went non-finite."""

    def __init__(self, blow_at):
        super().__init__(goal=1e9)
        self.blow_at = blow_at

    def step(self, state, action):
        nxt = super().step(state, action)
        blown = nxt.obs[0] > self.blow_at
        return nxt.replace(obs=jnp.where(blown, jnp.nan, nxt.obs), done=nxt.done | blown)


def test_an_episode_that_blows_up_is_counted_and_leaves_the_observation_range_finite():
    """Before: one NaN episode made obs_min / obs_max NaN, so the range report's every dimension was NaN
    (seen on the GPU: 'furthest tcp_pos[0] at |nan|') and nothing counted the blown-up episodes."""
    cfg = evaluate.EvalConfig(num_episodes=2)
    keys = evaluate.episode_keys(cfg)
    x0 = jax.vmap(lambda k: CounterEnv().reset(jax.random.split(k)[0]).obs[0])(keys)
    # x0 + 0.25 t for 40 steps ends at x0 + 10: only the episode that starts right of the middle passes it
    assert float(jnp.max(x0) - jnp.min(x0)) > 0.25
    env = BlowUpEnv(blow_at=float(jnp.mean(x0)) + 10.0 - 0.25 * 0.5)
    res = jax.device_get(evaluate.make_rollout(env, _chunk_planner(0.25), cfg)(None, keys))
    blown = int(np.argmax(x0))
    assert res["diverged"].tolist() == [i == blown for i in range(2)]
    assert np.isfinite(res["obs_min"]).all() and np.isfinite(res["obs_max"]).all()
    assert res["obs_max"][blown, 0] <= env.blow_at and res["length"][blown] < 40
    summary = stats.summarize(res)
    assert summary["diverged_episodes"] == 1 and summary["successes"] == 0
    from secd_jax import normalizer

    rep = stats.obs_range_report(res["obs_min"], res["obs_max"], normalizer.fit(np.array([[0.0, 0.0], [20.0, 40.0]])))
    assert np.isfinite(rep["worst_max_abs"])


@pytest.mark.slow
def test_all_seeds_in_one_program_equal_the_per_seed_evaluations():
    """evaluate.over_seeds (vmap over the params' seed axis, the episodes shared) gives every seed the
    numbers a separate evaluation of that seed gives: a tiny SECD-D policy on the integrator env."""
    from secd_jax import normalizer
    from secd_jax.policies import secd
    from secd_jax.policies.base import NetworkConfig

    policy = secd.make(secd.SECDConfig(variant="D", num_candidates=2, curve_head_init="default",
                                       network=NetworkConfig(down_dims=(8, 16), embed_dim=8, n_groups=4)),
                       obs_spec={"state": (2,)}, action_dim=1)
    seeds = 3
    params = jax.vmap(policy.init)(jax.random.split(jax.random.PRNGKey(0), seeds))
    obs_norm = normalizer.fit(np.array([[0.0, 0.0], [5.0, 40.0]], np.float32))
    act_norm = normalizer.fit(np.array([[-0.5], [1.0]], np.float32))
    env = CounterEnv(goal=2.0)
    cfg = evaluate.EvalConfig(num_episodes=4, episode_length=24)
    rollout = evaluate.make_rollout(env, evaluate.policy_planner(policy, obs_norm, act_norm), cfg)
    keys = evaluate.episode_keys(cfg)
    together = jax.device_get(evaluate.over_seeds(rollout)(params, keys))
    assert together["success"].shape == (seeds, 4) and together["phi"].shape[:2] == (seeds, 4)
    # the seeds' policies differ (the curve head is drawn, not zero, so each seed moves differently;
    # the clock head starts at zero, a uniform clock, in every seed)
    assert not np.array_equal(together["obs_max"][0], together["obs_max"][1])
    for s in range(seeds):
        alone = jax.device_get(rollout(jax.tree.map(lambda x: x[s], params), keys))
        assert set(alone) == set(together)
        for k, v in alone.items():
            if np.issubdtype(v.dtype, np.floating):  # the extra vmap may round differently (measured 2e-7)
                np.testing.assert_allclose(together[k][s], v, rtol=1e-5, atol=1e-6, err_msg=k)
            else:  # successes, lengths and call counts are identical
                np.testing.assert_array_equal(together[k][s], v, err_msg=k)
        got, want = stats.summarize({k: v[s] for k, v in together.items()}), stats.summarize(alone)
        for key in ("episodes", "successes", "success_rate", "mean_length", "policy_calls_mean"):
            assert got[key] == want[key], key


def test_an_mjx_rollout_refuses_frames_and_a_host_env_gets_them():
    """Frames are rendered by a host-simulated env while it steps; an MJX rollout records states instead."""
    import types

    mjx_env = types.SimpleNamespace(name="cup_place")
    with pytest.raises(ValueError, match="an MJX rollout does not render; record its states"):
        evaluate.make_rollout(mjx_env, None, evaluate.EvalConfig(), record_frames=(32, 24, "overview"))
    calls = []
    host = types.SimpleNamespace(make_rollout=lambda planner, cfg, **kw: calls.append(kw) or "rollout")
    assert evaluate.make_rollout(host, None, evaluate.EvalConfig(), record_frames=[32, 24, "agentview"]) == "rollout"
    assert evaluate.make_rollout(host, None, evaluate.EvalConfig()) == "rollout"
    assert calls[0]["record_frames"] == (32, 24, "agentview") and "record_frames" not in calls[1]
