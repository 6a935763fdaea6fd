"""Data parallelism over a device mesh: one training run's batch, one evaluation's episodes.

A run with `train.devices = N` (or 'auto': every local device) builds a 1-D mesh with axis 'data'
(`make_mesh`). The training state (parameters, AdamW and EMA) is replicated on every device; each
sampled batch `[S, B, ...]` is constrained to be split over 'data' along B (`shard_batch`), so each
device computes its B/N samples. The program is the 1-device program with sharding annotations
(`jax.jit` + `NamedSharding`, XLA's SPMD partitioner), so every global quantity stays global with no
per-family code:
  - the drifting estimator's scale S and lambda_tau are means over the whole batch (an all-reduce),
    exactly as `drifting.drift_field(axis_name=...)` computes them inside `shard_map`;
  - the loss is the batch mean, so the gradients are the average over devices (an all-reduce);
  - random draws are the 1-device draws: JAX's threefry is partitionable (`jax_threefry_partitionable`,
    on by default), so the noise of sample b is the same whichever device computes it.
Hence an N-device run of a global batch B equals the 1-device run of B up to float rounding (the
all-reduces sum in another order; tests/test_parallel.py measures it). Why not `shard_map` with
`axis_name`: inside it each device draws its own latents and positives, which would make every family's
loss take an axis name and slice global draws by hand to agree with the 1-device run; the partitioner
gets the same collectives without that. (`train.make_step(axis_name=...)` and the estimator's
`axis_name` remain for users who write their own `shard_map` programs.)

Evaluation splits its episodes over the same mesh (`split_episodes`): the episodes' keys `[E, 2]` are
padded to a multiple of N and sharded; each device steps E/N MJX episodes; the padding is dropped and
the (small) results are gathered onto every device.

Several hosts (`initialize`): JAX's distributed runtime joins the processes (run.coordinator /
run.num_processes / run.process_id, else JAX's JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES /
JAX_PROCESS_ID) and the mesh spans every device of every process. Each process runs the same global
program: every host reads the (shared) demonstrations file, and the batch indices and latents are
drawn from the global keys, so a run on H hosts equals the 1-host run of the same global batch (no
per-host data shards or per-host keys are needed for state-based datasets, which fit every host). Only
process 0 writes the run directory (`is_main_process`).
"""

from __future__ import annotations

import os

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "data"


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
    """Join JAX's distributed runtime when a coordinator is given (here or in JAX_COORDINATOR_ADDRESS,
    with JAX_NUM_PROCESSES and JAX_PROCESS_ID); returns whether it did. Call before anything else uses
    JAX. On CPU the processes' collectives go through gloo."""
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if not coordinator:
        return False
    env = {"num_processes": "JAX_NUM_PROCESSES", "process_id": "JAX_PROCESS_ID"}
    given = {"num_processes": num_processes, "process_id": process_id}
    for name, var in env.items():
        if given[name] is None:
            if os.environ.get(var) in (None, ""):
                raise ValueError(f"a coordinator ({coordinator}) was given but not {name}: set run.{name} or {var}")
            given[name] = int(os.environ[var])
    n, pid = given["num_processes"], given["process_id"]
    if not (isinstance(n, int) and n >= 1 and isinstance(pid, int) and 0 <= pid < n):
        raise ValueError(f"run.num_processes={n} and run.process_id={pid}: need num_processes >= 1 and "
                         f"0 <= process_id < num_processes")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU only; accelerators use their own
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=n, process_id=pid)
    return True


def is_main_process() -> bool:
    """Process 0 logs and writes the run directory; the others compute."""
    return jax.process_index() == 0


_barriers = [0]


def barrier(timeout_s: float = 1800.0) -> None:
    """Wait until every process gets here (nothing with one process). Called before a program's first
    collective: on CPU, gloo gives a peer 30 s to arrive there, while the processes' compilations of the
    same program can finish minutes apart on a loaded machine. The distributed runtime's barrier waits
    `timeout_s`."""
    if jax.process_count() == 1:
        return
    from jax._src import distributed

    _barriers[0] += 1
    distributed.global_state.client.wait_at_barrier(f"secd_parallel_{_barriers[0]}", int(timeout_s * 1000))


_stop_votes = [0]


def any_process(flag: bool, timeout_s: float = 1800.0) -> bool:
    """True when `flag` is true in ANY process (each process calls it at the same point of the loop):
    the training loop's stop vote (`progress.StopOnSignal`), so that all processes stop at the same
    iteration. Through the distributed runtime's key-value store, not a device collective: process 0
    may arrive minutes late (writing a checkpoint) and a CPU collective gives a peer 30 s."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax._src import distributed

    client = distributed.global_state.client
    _stop_votes[0] += 1
    key = f"secd_stop_{_stop_votes[0]}"
    client.key_value_set(f"{key}_{jax.process_index()}", "1" if flag else "0")
    return any(client.blocking_key_value_get(f"{key}_{p}", int(timeout_s * 1000)) == "1"
               for p in range(jax.process_count()))


def resolve_devices(devices: int | str) -> int:
    """`train.devices` -> a device count: 'auto' = every device (of every process); an int must be that
    many or fewer (all of them when there are several processes)."""
    available = jax.device_count()
    if devices == "auto":
        return available
    if not isinstance(devices, (int, np.integer)) or isinstance(devices, bool) or devices < 1:
        raise ValueError(f"train.devices must be a positive integer or 'auto'; got {devices!r}")
    if devices > available:
        raise ValueError(f"train.devices={devices} but this process sees {available} {jax.default_backend()} "
                         f"device(s): {jax.devices()}; use train.devices=auto or at most {available}")
    if jax.process_count() > 1 and devices != available:
        raise ValueError(f"train.devices={devices}: with {jax.process_count()} processes the mesh spans all "
                         f"{available} devices; use train.devices=auto")
    return int(devices)


def make_mesh(devices: int | str) -> Mesh:
    """A 1-D mesh of the first `devices` devices (every process's, in process order), axis 'data'."""
    n = resolve_devices(devices)
    return Mesh(np.array(jax.devices()[:n]), (AXIS,))


def check_batch(mesh: Mesh, batch_size: int) -> None:
    """The global batch must split evenly: every device computes the same number of samples."""
    n = mesh.size
    if batch_size % n:
        raise ValueError(f"train.batch_size={batch_size} does not split over train.devices={n}: use a multiple of "
                         f"{n} (e.g. {max(n, batch_size // n * n)} or {(batch_size // n + 1) * n})")


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Every leaf on every device of the mesh (the training state, the dataset). With several processes
    every process passes the same values (JAX checks it, a collective: hence the barrier first)."""
    barrier()
    return jax.device_put(tree, replicated(mesh))


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Inside a traced program: constrain every leaf `[B, ...]` to be split over 'data' along axis 0.
    Under `vmap` over seeds the seed axis is left unsharded (JAX inserts it), so a seeded batch
    `[S, B, ...]` is split along B."""
    spec = NamedSharding(mesh, PartitionSpec(AXIS))
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, spec), batch)


def sharded_sampler(sampler: Callable, mesh: Mesh) -> Callable:
    """sampler(data, key) -> batch, its batch split over the mesh."""

    def sample(data, key):
        return shard_batch(sampler(data, key), mesh)

    return sample


def split_episodes(seeds_rollout: Callable, mesh: Mesh | None) -> Callable:
    """seeds_rollout(params [S, ...], keys [E, 2]) -> results [S, E, ...], with the E episodes split over
    the mesh's devices (keys padded to a multiple of the device count with copies of the first key; the
    padded episodes are dropped from the results). With no mesh or one device: `seeds_rollout` itself."""
    if mesh is None or mesh.size == 1:
        return seeds_rollout
    n = mesh.size
    episodes_sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    # the results [S, E, ...] onto every device, so every process can read them (several hosts)
    gathered = jax.jit(lambda params, keys: seeds_rollout(params, keys), out_shardings=replicated(mesh))
    compiled = {}  # compiled ahead, so that the processes meet at a barrier before running it

    def rollout(params, keys):
        e = keys.shape[0]
        pad = -e % n
        keys = np.asarray(jax.device_get(keys))
        if pad:
            keys = np.concatenate([keys, np.broadcast_to(keys[:1], (pad,) + keys.shape[1:])], axis=0)
        params, keys = replicate(params, mesh), jax.device_put(keys, episodes_sharding)
        shapes = jax.tree.map(lambda x: (x.shape, x.dtype), (params, keys))
        key = str(shapes)
        if key not in compiled:
            compiled[key] = gathered.lower(params, keys).compile()
        barrier()
        out = compiled[key](params, keys)
        return jax.tree.map(lambda x: x[:, :e], out) if pad else out

    rollout.delay = getattr(seeds_rollout, "delay", None)
    return rollout
