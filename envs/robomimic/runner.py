"""Closed-loop RoboMimic evaluation: robosuite envs in CPU worker processes, the policy batched on the
JAX device.

    rollout = make_rollout(env, planner, eval_cfg)      # env: envs.robomimic.RobomimicEnv
    res = rollout(params, keys [E, 2])                  # the MJX evaluator's results, [E] per episode
    res = rollout.over_seeds(params [S, ...], keys)     # every trained seed in one pass, [S, E]

The loop (all seeds x episodes of one evaluation share it):
    every slot (one robosuite env in a worker) holds one (seed, episode) at a time; at each chunk
    boundary ONE jitted call plans a chunk for every slot at once ([S, slots per seed, n_obs, Do] ->
    [S, slots, H, Da]); each worker then executes its slots' n_execute commands, stopping an episode
    at its first success or at the horizon; a slot whose episode ended takes the next episode of its
    seed at the next chunk boundary. So the policy runs on the device in batches while the physics
    runs on every core, and episodes are the MJX evaluator's: start from the first frame repeated,
    plan from the newest observation (index n_obs - 1), skip `inference_delay` commands of a chunk
    planned that many steps earlier, end on success or at the horizon.

Episode e starts from robosuite's reset with its generator seeded from `keys[e]` (object placement and
robot noise; with robosuite's hard reset, also the model's random object sizes, as in RoboMimic's own
evaluation), so episode e is the same for every seed and every evaluation.

The worker pool outlives one evaluation (a training run evaluates through the same workers) and
survives a crashed worker: the parent logs every slot's seed and executed actions, so a replacement
worker resets and replays them, then the round is sent again (MuJoCo on one machine is deterministic).
A worker that dies `MAX_RESTARTS` times in one round raises RuntimeError.

Frames (`record_frames=(width, height, camera)`, what `secd_jax.media` writes as videos): robosuite
rebuilds its model at every reset (random object sizes), so state rows alone cannot be replayed
after the rollout as the MJX videos are; instead each worker renders its slot's scene with
`mujoco.Renderer` on robosuite's own MjModel / MjData after every executed step (and once at the
reset, kept only for an episode that ends there). Rendering reads the simulation and never steps it,
so an episode plays out the same with and without frames; without `record_frames` no command asks
for a frame and no renderer is made. A worker defaults MUJOCO_GL to egl (`envs.render.default_gl`)
before mujoco loads; one that cannot make a GL context answers with `envs.render.NoGLBackend`.

Workers are spawned, so a Python script that evaluates a RoboMimic task (experiment.run, secd eval's
code) needs the `if __name__ == "__main__":` guard: without it every spawned worker re-runs the script
and dies at start-up (the `secd` command line has the guard).
"""

from __future__ import annotations

import atexit
import json
import multiprocessing as mp
import os
import signal
from typing import Any, Callable, Sequence

import numpy as np

from envs import render

MAX_RESTARTS = 3
ENVS_PER_WORKER = 4  # robosuite envs per worker: ~100 MB each; more slots hide the policy call's latency


# ---------------------------------------------------------------------------------------- worker
def _worker_main(conn, env_args_json: str, obs_keys: Sequence[str], n_envs: int, expert_task: str | None) -> None:
    """A worker process: n_envs robosuite envs, built on first use, stepping the commands it is sent.

    Commands (a list per message, one result each, in order); `frame` is None or (width, height,
    camera): with one, reset and step also return the frames rendered after the reset / each step:
      ("reset", slot, seed[, frame])              -> (obs [Do], success[, frames [1, H, W, 3] uint8])
      ("step", slot, actions [k, Da][, frame])    -> (obs [n, Do], success, n[, frames [n, H, W, 3]]): stops
                                                     at the first success
      ("replay", slot, seed, actions [N, Da])     -> None: reset, then execute every action
      ("expert", slot, seed, horizon, post)       -> one scripted-expert episode (envs.robomimic.experts)
      ("sizes", slot)                             -> {key: size} of the policy's keys (a missing key raises)
      ("observe", slot, model_file, states [T, S]) -> envs.robomimic.demos.observe_states
      ("replay_demo", slot, model_file, states, actions) -> envs.robomimic.demos.replay_observed
    A command that raises sends ("error", message) instead of the results ("gl_error" when no GL
    context could be made for a frame) and the worker goes on.
    """
    # a Ctrl-C / `timeout -s INT` reaches the whole process group: the parent's trainer stops after its
    # iteration (progress.StopOnSignal), which may still be evaluating here; the parent ends the workers
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    render.default_gl()  # before robosuite imports mujoco: the backend is fixed at that import
    from envs.robomimic import suite

    env_args = json.loads(env_args_json)
    envs: list[Any] = [None] * n_envs
    renderers: list[Any] = [None] * n_envs  # per slot: (MjModel, (width, height), mujoco.Renderer)

    def env(slot):
        if envs[slot] is None:
            envs[slot] = suite.make_env(env_args)
        return envs[slot]

    def frame(slot, e, spec) -> np.ndarray:
        """[H, W, 3] of slot's scene; a renderer per model (robosuite's hard reset makes a new one)."""
        width, height, camera = spec
        model, cached = e.sim.model._model, renderers[slot]
        if cached is None or cached[0] is not model or cached[1] != (width, height):
            if cached is not None:
                cached[2].close()
                renderers[slot] = None
            renderers[slot] = cached = (model, (width, height), render.make_renderer(model, width, height))
        return render.render_frame(cached[2], e.sim.data._data, camera)

    def run(cmd):
        kind, slot = cmd[0], cmd[1]
        e = env(slot)
        if kind == "reset":
            raw = suite.reset(e, cmd[2])
            out = (suite.flat_obs(raw, obs_keys), bool(e._check_success()))
            spec = cmd[3] if len(cmd) > 3 else None
            return out if spec is None else out + (frame(slot, e, spec)[None],)
        if kind == "step":
            spec = cmd[3] if len(cmd) > 3 else None
            obs, frames, success = [], [], False
            for a in cmd[2]:
                raw, _, _, _ = e.step(np.asarray(a, np.float64))
                obs.append(suite.flat_obs(raw, obs_keys))
                if spec is not None:
                    frames.append(frame(slot, e, spec))
                success = bool(e._check_success())
                if success:
                    break
            out = (np.stack(obs), success, len(obs))
            return out if spec is None else out + (np.stack(frames),)
        if kind == "replay":
            suite.reset(e, cmd[2])
            for a in cmd[3]:
                e.step(np.asarray(a, np.float64))
            return None
        if kind == "expert":
            from envs.robomimic import experts

            return experts.record_episode(e, expert_task, seed=cmd[2], horizon=cmd[3], post_success_steps=cmd[4])
        if kind == "sizes":
            return suite.obs_sizes(suite.reset(e, 0), obs_keys, f"robosuite env {env_args['env_name']!r}")
        if kind in ("observe", "replay_demo"):
            from envs.robomimic import demos

            if kind == "observe":
                return demos.observe_states(e, cmd[2], cmd[3], obs_keys)
            return demos.replay_observed(e, cmd[2], cmd[3], cmd[4], obs_keys)
        raise ValueError(f"unknown worker command {kind!r}")

    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                return
            if msg is None:
                return
            try:
                conn.send(("ok", [run(c) for c in msg]))
            except render.NoGLBackend as exc:  # the parent tells this apart: the run goes on without videos
                conn.send(("gl_error", str(exc)))
            except Exception as exc:  # a bad input: report it, keep the worker
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:  # free the GL contexts while EGL is loaded (at interpreter exit their finalisers find it gone)
        for cached in renderers:
            if cached is not None:
                cached[2].close()


class Pool:
    """`workers` processes with `envs_per_worker` robosuite envs each: slots 0..workers*envs_per_worker-1,
    slot i in worker i // envs_per_worker. Processes are spawned (never forked: the parent holds JAX's
    threads) and import no JAX device code."""

    def __init__(self, env_args: dict, obs_keys: Sequence[str], workers: int, envs_per_worker: int = ENVS_PER_WORKER,
                 expert_task: str | None = None):
        if workers < 1 or envs_per_worker < 1:
            raise ValueError(f"a pool needs >= 1 worker and >= 1 env per worker; got {workers}, {envs_per_worker}")
        self._args = (json.dumps(env_args), tuple(obs_keys), envs_per_worker, expert_task)
        self.workers, self.envs_per_worker = workers, envs_per_worker
        self.restarts = 0
        self._ctx = mp.get_context("spawn")
        self._procs: list[Any] = [None] * workers
        self._conns: list[Any] = [None] * workers
        # per slot: (seed, [action arrays executed since its reset]) for replay after a crash
        self.logs: dict[int, tuple[int, list[np.ndarray]]] = {}
        for w in range(workers):
            self._start(w)
        atexit.register(self.close)

    @property
    def slots(self) -> int:
        return self.workers * self.envs_per_worker

    def pid(self, worker: int) -> int:
        return self._procs[worker].pid

    def _start(self, w: int) -> None:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_worker_main, args=(child, *self._args), daemon=True)
        proc.start()
        child.close()
        self._procs[w], self._conns[w] = proc, parent

    def _restart(self, w: int) -> None:
        """Replace worker w and bring its slots back to where the log says they are."""
        self.restarts += 1
        try:
            self._conns[w].close()
            self._procs[w].kill()
            self._procs[w].join(5)
        except Exception:
            pass
        self._start(w)
        lo = w * self.envs_per_worker
        replays = [("replay", slot - lo, seed, np.concatenate(acts) if acts else np.zeros((0, 1)))
                   for slot, (seed, acts) in sorted(self.logs.items()) if lo <= slot < lo + self.envs_per_worker]
        if replays:
            self._conns[w].send(replays)
            status, out = self._conns[w].recv()
            if status != "ok":
                raise RuntimeError(f"robomimic worker {w}: replay after a restart failed: {out}")

    def round(self, commands: dict[int, list[tuple]]) -> dict[int, list[Any]]:
        """Send each worker its commands ({slot: [cmd without the slot], ...} grouped per worker), in
        parallel, and return {slot: [results]}; a crashed worker is restarted and its share resent."""
        per_worker: dict[int, list[tuple[int, tuple]]] = {}
        for slot, cmds in commands.items():
            w = slot // self.envs_per_worker
            per_worker.setdefault(w, []).extend((slot, c) for c in cmds)
        pending = dict(per_worker)
        results: dict[int, list[Any]] = {slot: [] for slot in commands}
        tries = {w: 0 for w in pending}
        errors: list[tuple[str, str]] = []  # raised once every sent worker has answered: an answer left in a
        while pending:                      # pipe would be read as the reply to the next round
            sent = []
            for w, items in pending.items():
                msg = [(c[0], slot % self.envs_per_worker, *c[1:]) for slot, c in items]
                try:
                    self._conns[w].send(msg)
                    sent.append(w)
                except (BrokenPipeError, OSError):
                    pass  # dead: handled with the failed receives below
            failed = [w for w in pending if w not in sent]
            for w in sent:
                try:
                    status, out = self._conns[w].recv()
                except (EOFError, ConnectionResetError, OSError):
                    failed.append(w)
                    continue
                if status != "ok":
                    errors.append((status, f"robomimic worker {w}: {out}"))
                    continue
                for (slot, _), r in zip(pending[w], out):
                    results[slot].append(r)
            done = [w for w in pending if w not in failed]
            for w in done:
                del pending[w]
            if errors:
                gl = [m for status, m in errors if status == "gl_error"]
                if gl:
                    raise render.NoGLBackend(gl[0])
                raise RuntimeError("; ".join(m for _, m in errors))
            for w in failed:
                tries[w] += 1
                if tries[w] > MAX_RESTARTS:
                    raise RuntimeError(f"robomimic worker {w} died {tries[w]} times in one round")
                self._restart(w)
        return results

    def close(self) -> None:
        for w, (proc, conn) in enumerate(zip(self._procs, self._conns)):
            if proc is None:
                continue
            try:
                conn.send(None)
            except Exception:
                pass
            proc.join(2)
            if proc.is_alive():
                proc.kill()
                proc.join(2)
            self._procs[w] = None


_POOLS: dict[tuple, Pool] = {}


def worker_count(requested: int | None) -> int:
    """Worker processes of an evaluation: `eval.workers`, or every core of the machine (None)."""
    return int(requested) if requested else max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                                                 else os.cpu_count() or 1)


def shared_pool(env, workers: int | None, min_slots: int = 1, n_seeds: int = 1) -> Pool:
    """The process-wide pool of `env` (an envs.robomimic.RobomimicEnv) with `workers` workers (None: every
    core), built once and reused by every evaluation of the run; envs per worker grow to hold at
    least `min_slots` slots, up to ENVS_PER_WORKER, and always at least one slot per seed. A live pool
    with at least that many envs per worker serves a smaller call (a run's videos, diagnose's re-runs)
    instead of a second set of processes; one with fewer is closed and replaced by a larger one."""
    n = worker_count(workers)
    per = max(-(-n_seeds // n), min(ENVS_PER_WORKER, -(-min_slots // n)), 1)
    key = (env.env_args_json, env.obs_keys, n)
    pool = _POOLS.get(key)
    if pool is None or pool.envs_per_worker < per:
        if pool is not None:
            pool.close()
        pool = _POOLS[key] = Pool(env.env_args, env.obs_keys, n, per)
    return pool


def run_commands(env, commands: Sequence[tuple], workers: int | None = None) -> list[Any]:
    """Independent worker commands (each without its slot: ("observe", model_file, states), ...) spread
    over the shared pool of `env`, in parallel; their results in order."""
    pool = shared_pool(env, workers, min_slots=len(commands))
    per_slot: dict[int, list[tuple]] = {}
    for i, cmd in enumerate(commands):
        per_slot.setdefault(i % pool.slots, []).append(cmd)
    res = pool.round(per_slot)
    return [res[i % pool.slots][i // pool.slots] for i in range(len(commands))]


# --------------------------------------------------------------------------------------- rollout
def episode_seeds(keys) -> list[int]:
    """An integer generator seed per episode key [E, 2] (the key's two words)."""
    k = np.asarray(keys, np.uint64).reshape(len(keys), -1)
    return [int(a) << 32 | int(b) for a, b in k[:, :2]]


def make_rollout(env, planner, cfg, *, record_qpos: bool = False, info_keys: tuple = (),
                 record_frames: tuple[int, int, str] | None = None) -> Callable:
    """The host twin of `secd_jax.evaluate.make_rollout` for a RobomimicEnv: rollout(params, keys [E, 2])
    -> success [E] bool, length [E] int32, policy_calls [E] int32, obs_min / obs_max [E, Do]; its
    `.over_seeds(params [S, ...], keys)` returns [S, E, ...] for every seed in one pass, and `.delay` is
    `latency.resolve`'s record. info_keys: none apply (no conveyor). record_frames (width, height,
    camera): also `frames`, per episode [T, H, W, 3] uint8 rendered by the workers after each of its T
    executed steps (a list, [S][E] from over_seeds; an episode that ends at its reset gets its reset
    frame). record_qpos is refused: robosuite's state rows do not replay without each episode's own
    model, so videos come from record_frames."""
    import jax

    from secd_jax import latency

    if record_qpos:
        raise ValueError("RoboMimic rollouts record no state rows (robosuite rebuilds its model at every reset, so "
                         "they would not replay); ask for rendered frames with record_frames=(width, height, camera)")
    if getattr(planner, "step_fn", None) is not None or getattr(planner, "to_env_action", None) is not None:
        raise ValueError("the RoboMimic runner executes a policy's chunks as the dataset's own actions (no scripted "
                         "planner, task.action_repr='delta')")
    horizon, n_obs = planner.horizon, planner.n_obs_steps
    start = n_obs - 1
    resolved = latency.resolve(cfg, env, getattr(planner, "method", None), getattr(planner, "nfe", None))
    n_exec, delay = cfg.n_execute, resolved["inference_delay"]
    if start + delay + n_exec > horizon:
        raise ValueError(f"plan index {start} + {latency.describe(resolved)} + n_execute {n_exec} must be <= the "
                         f"chunk horizon {horizon}")
    length = cfg.episode_length or env.config.episode_length
    n_chunks = -(-length // n_exec)
    workers = getattr(cfg, "workers", None)
    plan = jax.jit(jax.vmap(jax.vmap(planner, in_axes=(None, 0, None, 0)), in_axes=(0, 0, None, 0)))  # (chunks, phi)

    def chunk_keys(keys):
        run_keys = jax.vmap(lambda k: jax.random.split(k)[1])(keys)
        return np.asarray(jax.vmap(lambda k: jax.random.split(k, n_chunks))(run_keys))  # [E, n_chunks, 2]

    def over_seeds(params, keys):
        n_seeds = int(jax.tree.leaves(params)[0].shape[0])
        n_eps = int(np.shape(keys)[0])
        pool = shared_pool(env, workers, min_slots=n_seeds * n_eps, n_seeds=n_seeds)
        return run_episodes(pool, lambda hist, k: np.asarray(plan(params, hist, None, k)[0]), n_seeds,
                            episode_seeds(keys), chunk_keys(keys), n_obs=n_obs, delay=delay, n_exec=n_exec,
                            start=start, length=length, obs_dim=env.observation_size, frame=record_frames)

    def rollout(params, keys):
        out = over_seeds(jax.tree.map(lambda x: x[None], params), keys)
        return {k: v[0] for k, v in out.items()}

    rollout.over_seeds = over_seeds
    rollout.delay = resolved
    return rollout


def run_episodes(pool: Pool, plan: Callable, n_seeds: int, seeds: Sequence[int], chunk_keys: np.ndarray, *,
                 n_obs: int, delay: int, n_exec: int, start: int, length: int, obs_dim: int,
                 frame: tuple[int, int, str] | None = None) -> dict[str, Any]:
    """Every (seed s, episode e) through the pool; plan(hist [S, B, n_obs, Do], keys [S, B, 2]) ->
    chunks [S, B, H, Da] is called once per chunk boundary for all slots (B per seed; a slot without an
    episode plans from a stale history and its chunk is dropped). Returns [S, E] results; with `frame`
    (width, height, camera) every reset and step command asks for frames and "frames" [S][E] holds each
    episode's [T, H, W, 3] (its reset frame alone when T is 0)."""
    n_eps = len(seeds)
    ask = () if frame is None else (tuple(frame),)  # appended to reset / step commands: nothing when None
    if pool.slots < n_seeds:
        raise ValueError(f"a pool of {pool.slots} slots cannot hold one episode of each of {n_seeds} seeds")
    per_seed = min(pool.slots // n_seeds, n_eps)
    n_hist = n_obs + delay
    out = {"success": np.zeros((n_seeds, n_eps), bool), "length": np.zeros((n_seeds, n_eps), np.int32),
           "policy_calls": np.zeros((n_seeds, n_eps), np.int32),
           "obs_min": np.zeros((n_seeds, n_eps, obs_dim), np.float32),
           "obs_max": np.zeros((n_seeds, n_eps, obs_dim), np.float32)}
    queue = [list(range(n_eps)) for _ in range(n_seeds)]  # episodes each seed has yet to start
    job = np.full((n_seeds, per_seed), -1)                 # episode of each slot (-1: none)
    hist = np.zeros((n_seeds, per_seed, n_hist, obs_dim), np.float32)
    steps = np.zeros((n_seeds, per_seed), np.int32)
    calls = np.zeros((n_seeds, per_seed), np.int32)
    lo, hi = np.zeros((n_seeds, per_seed, obs_dim), np.float32), np.zeros((n_seeds, per_seed, obs_dim), np.float32)
    slot_of = lambda s, b: s * per_seed + b
    pool.logs.clear()
    if frame is not None:
        out["frames"] = [[None] * n_eps for _ in range(n_seeds)]
        shots: dict[tuple[int, int], list[np.ndarray]] = {}  # (s, b) -> [reset frame, step frames ...]

    def finish(s, b, success):
        e = job[s, b]
        out["success"][s, e], out["length"][s, e], out["policy_calls"][s, e] = success, steps[s, b], calls[s, b]
        out["obs_min"][s, e], out["obs_max"][s, e] = lo[s, b], hi[s, b]
        if frame is not None:  # one frame per executed step, as the MJX videos replay one state row per step
            f = shots.pop((s, b))
            out["frames"][s][e] = np.concatenate(f[1:] if len(f) > 1 else f)
        job[s, b] = -1
        pool.logs.pop(slot_of(s, b), None)

    while True:
        # slots without an episode take their seed's next one (reset round)
        resets = {}
        for s in range(n_seeds):
            for b in range(per_seed):
                if job[s, b] < 0 and queue[s]:
                    job[s, b] = queue[s].pop(0)
                    resets[slot_of(s, b)] = [("reset", seeds[job[s, b]], *ask)]
        if resets:
            res = pool.round(resets)
            for slot, [(obs, success, *shot)] in res.items():
                s, b = divmod(slot, per_seed)
                if frame is not None:
                    shots[s, b] = list(shot)
                hist[s, b] = obs
                lo[s, b] = hi[s, b] = obs
                steps[s, b] = calls[s, b] = 0
                pool.logs[slot] = (seeds[job[s, b]], [])
                if success:  # solved at reset: nothing to do (MJX: done from the start)
                    finish(s, b, True)
        live = job >= 0
        if not live.any():
            if not any(queue):
                return out
            continue
        keys = np.zeros((n_seeds, per_seed, 2), np.uint32)
        for s, b in zip(*np.nonzero(live)):
            keys[s, b] = chunk_keys[job[s, b], calls[s, b]]
        chunks = plan(hist[:, :, :n_obs], keys)
        actions = chunks[:, :, start + delay: start + delay + n_exec]
        steps_cmd = {}
        for s, b in zip(*np.nonzero(live)):
            k = min(n_exec, length - int(steps[s, b]))
            steps_cmd[slot_of(s, b)] = [("step", actions[s, b, :k], *ask)]
            calls[s, b] += 1
        res = pool.round(steps_cmd)
        for slot, [(obs, success, n, *shot)] in res.items():
            s, b = divmod(slot, per_seed)
            if frame is not None:
                shots[s, b].extend(shot)
            pool.logs[slot][1].append(np.asarray(actions[s, b, :n]))
            hist[s, b] = np.concatenate([hist[s, b], obs], 0)[-n_hist:]
            lo[s, b] = np.minimum(lo[s, b], obs.min(0))
            hi[s, b] = np.maximum(hi[s, b], obs.max(0))
            steps[s, b] += n
            if success or steps[s, b] >= length:
                finish(s, b, success)
