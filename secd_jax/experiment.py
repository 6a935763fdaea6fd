"""The main job: demonstrations -> data -> one trainer (N seeds in one program) -> closed-loop evaluation
-> checkpoints, metrics, report, videos and clock plots, all under one run directory.

    run_dir/config.json        the full config (also inside every checkpoint)
    run_dir/metrics.jsonl      one line per logged iteration (per-seed losses) and per evaluation
    run_dir/tensorboard/seed_<s>/  the same scalars as TensorBoard event files (run.tensorboard)
    run_dir/normalizers.json   obs / action normalisers fitted on the training split
    run_dir/ckpt_*.npz/.json   checkpoints (see secd_jax.checkpoint); best.npz; last.json
    run_dir/results.json       per-seed best / final-five mean, across-seed mean and std, last eval
    run_dir/videos/*.mp4/.png  rollouts of the final EMA policy; run_dir/clock.png the predicted clock
"""

from __future__ import annotations

import json
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from secd_jax import checkpoint, config as config_lib, data as data_lib, evaluate, normalizer, tensorboard, train
from secd_jax.policies import registry


def log(msg: str) -> None:
    print(f"[secd {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def make_env(cfg: config_lib.ExperimentConfig):
    import envs

    return envs.make(cfg.task.name, **dict(cfg.task.env))


def ensure_demos(cfg: config_lib.ExperimentConfig, env, run_dir: pathlib.Path) -> pathlib.Path:
    """The demo file of the task: the configured path, or expert demos generated once into run_dir."""
    if cfg.task.demos:
        path = pathlib.Path(cfg.task.demos)
        if not path.exists():
            raise ValueError(f"task.demos = {path} does not exist (omit it to generate expert demonstrations)")
        return path
    path = run_dir / "demos.hdf5"
    if path.exists():
        return path
    from envs import demos

    log(f"generating {cfg.task.num_demos} expert demonstrations of {env.name} -> {path}")
    episodes, stats = demos.generate(env, cfg.task.num_demos, batch=min(64, cfg.task.num_demos), seed=cfg.task.demo_seed,
                                     progress=cfg.run.progress)
    demos.write_demos(str(path), episodes, demos.env_args(env))
    log(f"expert success rate {stats['success_rate']:.2f} over {stats['attempts']} attempts ({stats['seconds']:.0f} s)")
    return path


def obs_indices(env, keys: tuple[str, ...]) -> np.ndarray:
    """Positions of the chosen obs fields inside the env's flat observation, in `keys` order."""
    slices = env.obs_slices()
    unknown = [k for k in keys if k not in slices]
    if unknown:
        raise ValueError(f"task.obs_keys has unknown field(s) {unknown}; {env.name} observes {list(slices)}")
    return np.concatenate([np.arange(slices[k].start, slices[k].stop) for k in keys])


def prepare(cfg: config_lib.ExperimentConfig, run_dir: pathlib.Path):
    """Env, demonstrations, normalisers, device dataset, policy and the evaluator's rollout."""
    env = make_env(cfg)
    path = ensure_demos(cfg, env, run_dir)
    keys = cfg.task.obs_keys or env.obs_keys
    store = data_lib.load_dataset(path, obs_keys=keys)
    if store.action_dim != env.action_size:
        raise ValueError(f"{path}: actions are {store.action_dim}-D but {env.name} takes {env.action_size}-D actions")
    train_store, val_store = data_lib.split_store(store)
    obs_norm = normalizer.fit(train_store.state_obs(), "limits")
    action_norm = normalizer.fit(train_store.actions, "limits")
    obs_spec = {"state": (int(train_store.state_obs().shape[1]),)}
    teacher = load_teacher(cfg, obs_spec, store.action_dim)
    kwargs = {} if teacher is None else {"teacher_params": teacher}
    policy = registry.make_policy(cfg.policy_name, cfg.policy, obs_spec, store.action_dim, **kwargs)
    dataset = data_lib.to_device(train_store, horizon=policy.horizon, n_obs_steps=policy.n_obs_steps)
    dataset = data_lib.normalize_dataset(dataset, obs_norm, action_norm)
    idx = jnp.asarray(obs_indices(env, tuple(keys)))
    base = evaluate.policy_planner(policy, obs_norm, action_norm)

    def planner(params, history, state, key):
        return base(params, history[:, idx], state, key)

    planner.horizon, planner.n_obs_steps = base.horizon, base.n_obs_steps
    info = {
        "demos": str(path),
        "episodes": store.num_episodes,
        "train_episodes": train_store.num_episodes,
        "val_episodes": 0 if val_store is None else val_store.num_episodes,
        "frames": store.num_frames,
        "obs_keys": list(keys),
    }
    return env, policy, dataset, (obs_norm, action_norm), planner, info


def load_teacher(cfg: config_lib.ExperimentConfig, obs_spec, action_dim: int):
    """EMA parameters (seed 0) of the teacher run a distilled method needs, or None for other methods."""
    needed = registry.teacher_name(cfg.policy_name)
    if needed is None:
        if cfg.teacher_checkpoint:
            raise ValueError(f"teacher_checkpoint is set but policy {cfg.policy_name!r} is not distilled")
        return None
    if not cfg.teacher_checkpoint:
        raise ValueError(f"policy {cfg.policy_name!r} is distilled from a {needed!r} run: pass --teacher.checkpoint=PATH")
    path = pathlib.Path(cfg.teacher_checkpoint)
    arrays, meta = checkpoint.load(path)
    tcfg = config_lib.from_dict(meta["config"])
    if tcfg.policy_name != needed:
        raise ValueError(f"{path} is a {tcfg.policy_name!r} run; {cfg.policy_name!r} needs a {needed!r} teacher")
    if tcfg.task.name != cfg.task.name:
        raise ValueError(f"{path} was trained on {tcfg.task.name!r}, not {cfg.task.name!r}")
    teacher = registry.make_policy(tcfg.policy_name, tcfg.policy, obs_spec, action_dim)
    state = restore_state(arrays, teacher, tcfg.train, where=str(path))
    log(f"teacher: {tcfg.policy_name} from {path} (step {meta['step']})")
    return _seed_params(state, 0)


def restore_state(arrays, policy, train_cfg, *, where: str) -> train.TrainState:
    """The TrainState stored in a checkpoint's arrays (as returned by `checkpoint.load(path)`)."""
    shapes = jax.eval_shape(lambda: train.init_states(policy, train_cfg, jax.random.PRNGKey(0)))
    state_arrays = {k: v for k, v in arrays.items() if k.startswith("state/")}
    return checkpoint.unflatten({"state": shapes}, state_arrays, where=where)["state"]


def _seed_params(state: train.TrainState, s: int):
    return jax.tree.map(lambda x: x[s], state.ema.params)


def resume_differences(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Dotted keys of the state-shaping sections (config.STATE_SECTIONS) that differ between a saved run's
    config and the current one (both `config.to_dict` views).

    The saved config is read back through `from_dict` first, so a setting added to the code after the
    run was saved counts as its default: only a current value that differs from that default blocks.
    """
    try:
        saved = config_lib.to_dict(config_lib.from_dict(saved))
    except (ValueError, TypeError):
        pass  # a config this build cannot rebuild: compare it as stored
    return checkpoint.config_differences({k: saved.get(k) for k in config_lib.STATE_SECTIONS},
                                         {k: current[k] for k in config_lib.STATE_SECTIONS})


def run(cfg: config_lib.ExperimentConfig) -> dict[str, Any]:
    """Train and evaluate; returns the results dict (also written to run_dir/results.json)."""
    run_dir = pathlib.Path(cfg.run.out_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_dict = config_lib.to_dict(cfg)
    previous = checkpoint.latest(run_dir)
    if previous is not None and not cfg.run.resume:
        raise ValueError(
            f"{run_dir} already holds a run (checkpoint {previous.name}); pass run.resume=true to continue it "
            f"or choose another run.out_dir. Nothing was overwritten."
        )
    if previous is not None:
        previous_arrays, meta = checkpoint.load(previous)
        diffs = resume_differences(meta["config"], cfg_dict)
        if diffs:
            raise ValueError(f"cannot resume {run_dir}: the config changed in {diffs}; these settings shape the trained state")

    env, policy, dataset, (obs_norm, action_norm), planner, info = prepare(cfg, run_dir)
    (run_dir / "config.json").write_text(json.dumps(cfg_dict, indent=1) + "\n")
    normalizer.save(run_dir / "normalizers.json", {"obs": obs_norm, "action": action_norm})
    log(f"{policy.name}: {info['train_episodes']} train / {info['val_episodes']} val episodes, "
        f"{info['frames']} frames; {cfg.train.seeds} seed(s), {cfg.train.steps} steps of batch {cfg.train.batch_size}")

    tcfg = cfg.train
    sampler = lambda data, key: data_lib.sample_batch(data, key, tcfg.batch_size, max_offset=tcfg.max_offset)
    history: list[list[dict]] = [[] for _ in range(tcfg.seeds)]
    if previous is None:
        state = train.init_states(policy, tcfg, jax.random.PRNGKey(cfg.run.seed))
    else:
        state = restore_state(previous_arrays, policy, tcfg, where=str(previous))
        history = meta["metrics"].get("eval_history", history)
        log(f"resumed from {previous.name} at step {meta['step']}")

    rollout = evaluate.make_rollout(env, planner, cfg.eval)
    eval_keys = evaluate.episode_keys(cfg.eval)
    metrics_file = open(run_dir / "metrics.jsonl", "a")
    boards = [tensorboard.SummaryWriter(run_dir / "tensorboard" / f"seed_{s}") for s in range(tcfg.seeds)] if cfg.run.tensorboard else []
    best = {"value": max([h[-1]["success_rate"] for h in history if h] or [-1.0])}
    n_params = policy.param_count(_seed_params(state, 0))

    def evaluate_all(st):
        out = []
        for s in range(tcfg.seeds):
            res = evaluate.summarize(rollout(_seed_params(st, s), eval_keys))
            out.append(res)
        return out

    def callback(iteration: int, st: train.TrainState, metrics: dict) -> None:
        step = iteration * tcfg.steps_per_iter
        last = step >= tcfg.steps
        if iteration % cfg.run.log_every == 0 or last:
            row = {"kind": "train", "step": step, **{k: np.asarray(v).tolist() for k, v in metrics.items()}}
            row["skipped_updates"] = np.asarray(jax.device_get(st.skipped)).tolist()
            metrics_file.write(json.dumps(row) + "\n")
            metrics_file.flush()
            for s, board in enumerate(boards):
                board.scalars(step, {f"train/{k}": np.asarray(v)[s] for k, v in metrics.items() if np.ndim(v) == 1})
        evaluated = False
        if iteration % cfg.run.eval_every == 0 or last:
            results = evaluate_all(st)
            for s, r in enumerate(results):
                history[s].append(dict(r, step=step))
            evaluated = True
            rates = [r["success_rate"] for r in results]
            for board, r in zip(boards, results):
                scalars = {f"eval/{k}": v for k, v in r.items() if isinstance(v, (int, float))}
                scalars["eval/success_ci95_low"], scalars["eval/success_ci95_high"] = r["success_ci95"]
                board.scalars(step, scalars)
            metrics_file.write(json.dumps({"kind": "eval", "step": step, "per_seed": results}) + "\n")
            metrics_file.flush()
            log(f"step {step}: success {np.mean(rates):.3f} per seed {rates} "
                f"(95% CI seed 0: [{results[0]['success_ci95'][0]:.2f}, {results[0]['success_ci95'][1]:.2f}])")
        if iteration % cfg.run.checkpoint_every == 0 or last:
            mean_rate = float(np.mean([h[-1]["success_rate"] for h in history])) if all(history) else -1.0
            is_best = evaluated and mean_rate > best["value"]
            if is_best:
                best["value"] = mean_rate
            tree = {"state": st, "normalizers": {"obs": obs_norm, "action": action_norm}}
            checkpoint.save(run_dir, step, tree, config=cfg_dict, metrics={"eval_history": history},
                            keep_last=cfg.run.keep_last, is_best=is_best)

    t0 = time.time()
    state = train.fit(policy, tcfg, dataset, sampler, state, callback=callback, progress=cfg.run.progress)
    train_seconds = time.time() - t0
    metrics_file.close()
    for board in boards:
        board.close()

    per_seed = [evaluate.training_report(h) for h in history]
    results = {
        "task": cfg.task.name,
        "policy": policy.name,
        "nfe": policy.nfe,
        "parameters": n_params,
        "data": info,
        "train_seconds": train_seconds,
        "steps": int(jax.device_get(state.step)[0]),
        "skipped_updates": np.asarray(jax.device_get(state.skipped)).tolist(),
        "per_seed": per_seed,
        "across_seeds": evaluate.seeds_report(per_seed),
        "final_eval": [h[-1] for h in history],
        "device": str(jax.devices()[0]),
    }
    if cfg.run.videos:
        results["media"] = media(cfg, env, planner, _seed_params(state, 0), run_dir)
    (run_dir / "results.json").write_text(json.dumps(results, indent=1, default=float) + "\n")
    return results


def media(cfg, env, planner, params, run_dir: pathlib.Path) -> dict[str, Any]:
    """Videos + contact sheets of the first episodes and the clock plot of episode 0."""
    from envs import render

    n = cfg.run.videos
    vcfg = evaluate.EvalConfig(num_episodes=n, n_execute=cfg.eval.n_execute, inference_delay=cfg.eval.inference_delay,
                               episode_length=cfg.eval.episode_length, seed=cfg.eval.seed)
    rollout = evaluate.make_rollout(env, planner, vcfg, record_qpos=True)
    res = jax.device_get(rollout(params, evaluate.episode_keys(vcfg)))
    out: dict[str, Any] = {"clock_plot": str(plot_clock(res["phi"][0], res["length"][0], cfg.eval.n_execute, run_dir / "clock.png"))}
    m = env.mj_model
    layout = {"qpos": int(m.nq), "qvel": int(m.nv), "mocap_pos": int(3 * m.nmocap)}
    videos = []
    try:
        for i in range(n):
            frames = render.render_states(m, res["states"][i][: int(res["length"][i])], layout, width=320, height=240)
            path = run_dir / "videos" / f"episode_{i}_{'success' if res['success'][i] else 'failure'}.mp4"
            render.write_mp4(frames, str(path), fps=1.0 / env.config.ctrl_dt)
            render.write_png(render.contact_sheet(frames), str(path.with_suffix(".png")))
            videos.append(str(path))
    except Exception as exc:  # no GL backend on this machine: keep the run's results, say why
        out["video_error"] = f"{type(exc).__name__}: {exc}"
        log(f"videos skipped: {out['video_error']} (set MUJOCO_GL=egl or osmesa)")
    out["videos"] = videos
    return out


def plot_clock(phi: np.ndarray, length: int, n_execute: int, path: pathlib.Path) -> pathlib.Path:
    """phi(u) against u for every chunk planned in one episode (colour = time of the plan)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phi = np.asarray(phi)
    chunks = max(1, -(-int(length) // n_execute))
    phi = phi[:chunks]
    u = np.linspace(0, 1, phi.shape[-1])
    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    cmap = plt.get_cmap("viridis")
    for i, p in enumerate(phi):
        ax.plot(u, p, color=cmap(i / max(1, len(phi) - 1)), lw=1.2, alpha=0.9)
    ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="uniform clock")
    ax.set_xlabel("u = h / (H - 1)")
    ax.set_ylabel("predicted clock  phi(u)")
    ax.set_title(f"execution clock over one episode ({len(phi)} chunks)")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, len(phi) * n_execute))
    fig.colorbar(sm, ax=ax, label="control step of the plan")
    ax.legend(loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
