"""Statistics of closed-loop evaluations, shared by the trainer, `secd eval`, `secd diagnose` and the
experiments tables: Wilson score intervals, the host-side summary of one evaluation, the per-run and
across-seed reports, and the closed-loop input-range report.

Everything here runs on the host over numpy arrays (a rollout's `jax.device_get` results); nothing is
traced.

    summarize(results)                  -> {episodes, successes, success_rate, success_ci95, ...}
    pooled_interval(successes, trials)  -> (rate, Wilson interval) of several seeds' episodes pooled
    training_report(history)            -> {best, final5_mean, evaluations}   (one seed's eval points)
    seeds_report(reports)               -> {stat: {mean, std, per_seed}}       (across seeds)
    obs_range_report(obs_min, obs_max, obs_norm, names) -> per-dimension closed-loop |normalised| peak
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from secd_jax import normalizer


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Two-sided Wilson score interval (95% by default) for a binomial proportion."""
    if trials <= 0:
        raise ValueError(f"trials must be >= 1; got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in [0, trials={trials}]; got {successes}")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def pooled_interval(successes, trials) -> tuple[float, tuple[float, float]]:
    """(rate, 95% Wilson interval) of the episodes of several seeds pooled into one binomial sample:
    sum(successes) of sum(trials). Per seed: successes [S] and trials [S] counts. It measures the
    episode noise of the seeds' mean; the across-seed spread (`seeds_report`'s std) is the other half."""
    k, n = int(np.sum(successes)), int(np.sum(trials))
    return k / max(n, 1), wilson_interval(k, n)


def summarize(results: Mapping[str, Any]) -> dict[str, Any]:
    """Host-side metrics of one evaluation: success with its Wilson interval, lengths, per-cup rates.

    Conveyor (results with active / delivered [E, N] and is_pair [E]): per-cup success of the active cups
    (`cups_delivered_rate`, `_ci95`), and per kind of episode (`single_*`, `pair_*`): episode success
    (for a pair episode, both cups retrieved: `pair_success_rate`, `pair_success_ci95`), per-cup success,
    and per cup slot of the pairs (`pair_cup_delivered_rate` / `_ci95`, slot 1 = the closely spaced one).
    """
    r = {k: np.asarray(v) for k, v in results.items()}
    n = int(r["success"].shape[0])
    k = int(r["success"].sum())
    lo, hi = wilson_interval(k, n)
    out = {
        "episodes": n,
        "successes": k,
        "success_rate": k / n,
        "success_ci95": [lo, hi],
        "mean_length": float(r["length"].mean()),
        "mean_length_success": float(r["length"][r["success"]].mean()) if k else None,
        "policy_calls_mean": float(r["policy_calls"].mean()),
    }
    if "phi" in r and r["phi"].ndim == 3:  # methods with an execution clock
        profile = clock_profile(r["phi"], r["policy_calls"])
        if profile is not None:
            out["clock_profile"] = profile
    if "diverged" in r:  # episodes that ended on a non-finite observation: the simulation blew up
        out["diverged_episodes"] = int(r["diverged"].astype(bool).sum())
    if "delivered" in r and "active" in r:
        active, delivered = r["active"].astype(bool), r["delivered"].astype(bool)
        _cups(out, "", delivered[active])
        if "is_pair" in r:
            pair = r["is_pair"].astype(bool)
            for name, mask in (("single", ~pair), ("pair", pair)):
                m = int(mask.sum())
                if m:
                    s = int(r["success"][mask].sum())
                    out[f"{name}_episodes"] = m
                    out[f"{name}_successes"] = s
                    out[f"{name}_success_rate"] = s / m
                    out[f"{name}_success_ci95"] = list(wilson_interval(s, m))
                    _cups(out, f"{name}_", delivered[mask][active[mask]])
            if pair.any():
                # each cup slot of the pairs separately: the second is the harder, closely spaced one
                slots = delivered[pair]
                n_pair = int(pair.sum())
                out["pair_cup_delivered_rate"] = [float(slots[:, j].mean()) for j in range(slots.shape[1])]
                out["pair_cup_delivered_ci95"] = [list(wilson_interval(int(slots[:, j].sum()), n_pair))
                                                  for j in range(slots.shape[1])]
                out["pair_second_cup_delivered_rate"] = out["pair_cup_delivered_rate"][1]
                out["pair_second_cup_delivered_ci95"] = out["pair_cup_delivered_ci95"][1]
    return out


def _cups(out: dict, prefix: str, delivered) -> None:
    """Per-cup success of the active cups: count, rate and a Wilson interval that treats the cups as
    independent trials (two cups of one episode are not quite: the interval is a little narrow)."""
    n, k = int(delivered.size), int(delivered.sum())
    out[f"{prefix}cups_active"] = n
    out[f"{prefix}cups_delivered"] = k
    out[f"{prefix}cups_delivered_rate"] = k / n if n else float("nan")
    if n:
        out[f"{prefix}cups_delivered_ci95"] = list(wilson_interval(k, n))


def clock_profile(phi: Any, policy_calls: Any, decimals: int = 4) -> dict[str, Any] | None:
    """The predicted execution clock over an evaluation: per horizon index h, the 10th, 50th and 90th
    percentile and the mean of phi_h over every chunk planned while its episode was live.

    phi [E, C, H]: the clock of each of an episode's C chunk slots (slots after its end are computed
    but never executed); policy_calls [E]: the chunks it planned while live (its first slots). Also
    `max_from_uniform`: the median clock's largest distance from the uniform clock h / (H - 1), the
    one number that says how far from a fixed rate the policy executes. None when no chunk was live."""
    phi = np.asarray(phi, np.float64)
    calls = np.asarray(policy_calls)
    live = np.arange(phi.shape[1])[None, :] < calls[:, None]  # [E, C]
    chunks = phi[live]  # [N, H]
    chunks = chunks[np.isfinite(chunks).all(axis=-1)]
    if not len(chunks):
        return None
    q10, q50, q90 = np.quantile(chunks, [0.1, 0.5, 0.9], axis=0)
    uniform = np.arange(phi.shape[-1]) / (phi.shape[-1] - 1)
    rnd = lambda a: np.round(a, decimals).tolist()
    return {"chunks": int(len(chunks)), "q10": rnd(q10), "median": rnd(q50), "q90": rnd(q90),
            "mean": rnd(chunks.mean(axis=0)), "max_from_uniform": round(float(np.abs(q50 - uniform).max()), decimals)}


def training_report(history: list[dict[str, Any]], last_k: int = 5) -> dict[str, Any]:
    """Best and mean-of-last-k success over the evaluation points of one run (SECD reports k = 5)."""
    if not history:
        raise ValueError("training_report needs at least one evaluation")
    rates = [h["success_rate"] for h in history]
    tail = rates[-last_k:]
    return {"best": max(rates), f"final{len(tail)}_mean": float(np.mean(tail)), "evaluations": len(rates)}


def seeds_report(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and std across seeds of each per-seed statistic (the spread the paper does not report)."""
    keys = [k for k in reports[0] if k != "evaluations"]
    out = {}
    for k in keys:
        vals = np.array([r[k] for r in reports], float)
        out[k] = {"mean": float(vals.mean()), "std": float(vals.std(ddof=1)) if len(vals) > 1 else 0.0, "per_seed": vals.tolist()}
    return out


def obs_range_report(obs_min: Any, obs_max: Any, obs_norm: Mapping, names: list[str] | None = None,
                     tol: float = 0.05) -> dict[str, Any]:
    """Closed-loop range of each normalised policy input against the training range [-1, 1].

    obs_min / obs_max [E, D]: per-episode raw extremes of the policy's inputs (rollout's obs_min/obs_max
    restricted to the policy's observation fields); obs_norm: the run's observation normaliser.
    Returns, per dimension, the largest |normalised value| seen and the fraction of episodes that left
    [-1 - tol, 1 + tol]; `worst` names the dimension that went furthest.
    """
    lo = np.asarray(normalizer.normalize(obs_norm, np.asarray(obs_min, np.float32)))
    hi = np.asarray(normalizer.normalize(obs_norm, np.asarray(obs_max, np.float32)))
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)  # a negative scale would swap them
    peak = np.maximum(np.abs(lo), np.abs(hi))  # [E, D]
    outside = (lo < -1 - tol) | (hi > 1 + tol)
    names = names or [str(i) for i in range(peak.shape[-1])]
    per_dim = {n: {"max_abs": float(peak[:, i].max()), "episodes_outside": float(outside[:, i].mean())}
               for i, n in enumerate(names)}
    worst = int(np.argmax(peak.max(axis=0)))
    return {"per_dim": per_dim, "worst": names[worst], "worst_max_abs": float(peak[:, worst].max()),
            "episodes_outside_any": float(outside.any(axis=-1).mean())}
