"""Evaluation: checkpoint × replanning settings × seeds × episodes → records, summaries, files.

One *setting* is a labelled `ReplanConfig` (a method with its thresholds or intervals).
`evaluate` builds one planner and one compiled batched runner (`rollout`) per setting
*structure* (`ReplanConfig.structure()`: the config without its thresholds / intervals, which
travel traced as `params["knobs"]`), runs every (seed, episode) pair of every setting and
turns the logs into one record per episode:

| field | meaning |
| --- | --- |
| setting, method, seed, episode | what ran; episode key = fold_in(PRNGKey(seed), episode) |
| return, normalized_score | sum of rewards; D4RL score (`scores.normalized_score`, NaN if none) |
| success, success_ever | manipulation: past the goal at the last / any logged step (else NaN) |
| length | env steps taken (before `done`) |
| diffusion_steps | denoiser forwards the decisions needed, per sample: plans, repairs, |
|  | likelihood checks and both classifier-free-guidance passes counted |
| plan_forwards | of those, plans and repairs only (what the paper counts) |
| kl_forwards | of those, likelihood checks only (diffusion_steps = plan + kl) |
| forwards_executed | forwards the hardware ran under the runner mode (vmap runs every branch) |
| keeps, replans_future, replans_scratch, replans_past | decisions of each kind |
| wall_time_s | the batched call's time / its episode count (compile time excluded) |
| finite | no NaN/inf in observations and rewards |

Every setting sees the same episode keys, so methods are compared on identical starts and
noise. `summarize` averages episodes within a seed, then reports mean ± standard error over
seeds (SE = sample std / √n_seeds; NaN for one seed).

RDM thresholds depend on the model's KL scale; `calibrate_thresholds` sets them from
quantiles of the KL of fresh, exactly executed plans (`planner.fresh_plan_kl`). Calibrate on
keys disjoint from the evaluation seeds (`check_disjoint_seeds`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdm_jax import checkpoint as ckpt
from rdm_jax import envs, rollout
from rdm_jax import model as model_lib
from rdm_jax import planner as planner_lib
from rdm_jax import progress as progress_lib
from rdm_jax import replan as rp
from rdm_jax.calibration import Calibration
from rdm_jax.envs import scores
from rdm_jax.envs.wrappers import StochasticActionWrapper

RECORD_FIELDS = (
    "setting",
    "method",
    "seed",
    "episode",
    "return",
    "normalized_score",
    "success",
    "success_ever",
    "length",
    "diffusion_steps",
    "diffusion_steps_per_step",
    "plan_forwards",
    "kl_forwards",
    "forwards_executed",
    "keeps",
    "replans_future",
    "replans_scratch",
    "replans_past",
    "wall_time_s",
    "finite",
)
# Per-episode numbers that `summarize` averages (mean ± SE over seeds).
SUMMARY_METRICS = (
    "return",
    "normalized_score",
    "success",
    "success_ever",
    "length",
    "diffusion_steps",
    "diffusion_steps_per_step",
    "plan_forwards",
    "kl_forwards",
    "forwards_executed",
    "replans_future",
    "replans_scratch",
    "replans_past",
    "wall_time_s",
)
_DECISION_FIELDS = ("keeps", "replans_future", "replans_scratch", "replans_past")  # Decision order


class EvalEnv(NamedTuple):
    """An environment set up for evaluation.

    Attributes:
      env: brax-style env (wrapped with `StochasticActionWrapper` when epsilon > 0).
      name: env name ("maze2d-umaze", "hopper", ...).
      episode_length: T, steps of the episode scan.
      goal_fn: env_state -> goal [obs_dim] for goal-conditioned planners, else None.
    """

    env: Any
    name: str
    episode_length: int
    goal_fn: Callable[[Any], jax.Array] | None


def make_eval_env(
    name: str,
    *,
    epsilon: float = 0.0,
    episode_length: int | None = None,
    goal_conditioned: bool = False,
    disturbance: str = "none",
    **env_kwargs: Any,
) -> EvalEnv:
    """Builds env `name` for evaluation.

    Args:
      name: env or dataset name (`envs.make`); unknown names raise ValueError.
      epsilon: probability of a uniform random action per step (paper locomotion: 0.03).
      episode_length: T (default: the env's D4RL length, Maze2D 300/600/800, else 1000).
      goal_conditioned: pass the maze goal (`rollout.maze_goal`) to the planner.
      disturbance: manipulation only: one of `manipulation.DISTURBANCES` ("none", "grasp",
        "nudge", "both"; `manipulation.DisturbanceWrapper`).
      **env_kwargs: forwarded to `envs.make` (e.g. physics="gym" for locomotion). NaN checks of
        actions are off unless `check_finite_actions=True` is passed; records flag non-finite
        episodes instead.
    """
    env_kwargs.setdefault("check_finite_actions", False)
    env = envs.make(name, **env_kwargs)
    if disturbance != "none":
        if envs.env_name_from_dataset(name) not in envs.MANIPULATION_ENVS:
            raise ValueError(
                f"disturbance={disturbance!r} exists for {list(envs.MANIPULATION_ENVS)}, not "
                f"{name!r}; expected 'none' (locomotion uses epsilon, mazes interventions)."
            )
        from rdm_jax.envs import manipulation

        env = manipulation.DisturbanceWrapper(env, disturbance)
    length = episode_length or getattr(env, "episode_length", None) or 1000
    if int(length) < 1:
        raise ValueError(f"episode_length must be >= 1; got {episode_length}.")
    if epsilon:
        env = StochasticActionWrapper(env, epsilon)
    goal_fn = rollout.maze_goal if goal_conditioned else None
    if goal_conditioned and envs.env_name_from_dataset(name) not in envs.MAZE_ENVS:
        raise ValueError(f"A goal-conditioned planner needs a maze env; got {name!r}.")
    return EvalEnv(env=env, name=name, episode_length=int(length), goal_fn=goal_fn)


def episode_keys(seeds: Sequence[int], episodes_per_seed: int) -> tuple[jax.Array, np.ndarray]:
    """Keys fold_in(PRNGKey(seed), episode) for every pair, seed-major.

    Returns:
      (keys [S*E, 2] uint32, pairs [S*E, 2] int (seed, episode)).
    """
    if not seeds:
        raise ValueError("seeds is empty; expected at least one evaluation seed.")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {list(seeds)} contain duplicates; expected distinct seeds.")
    if episodes_per_seed < 1:
        raise ValueError(f"episodes_per_seed must be >= 1; got {episodes_per_seed}.")
    pairs = np.array([(s, e) for s in seeds for e in range(episodes_per_seed)], np.int64)
    keys = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(int(s)), int(e)) for s, e in pairs])
    return keys, pairs


def check_disjoint_seeds(eval_seeds: Sequence[int], calibration_seed: int) -> None:
    """Raises ValueError if the calibration seed is also an evaluation seed."""
    if calibration_seed in set(eval_seeds):
        raise ValueError(
            f"calibration_seed={calibration_seed} is also an evaluation seed {list(eval_seeds)}; "
            "expected thresholds tuned on seeds disjoint from the evaluation seeds."
        )


def setting_label(config: rp.ReplanConfig) -> str:
    """A short file-safe label of a setting, e.g. 'rdm-f0.0123-s0.0456' or 'dd-s32-f8'.

    Short labels can collide (3 significant digits); `setting_labels` disambiguates a list.
    """
    m = config.method
    if config.uses_likelihood:
        return f"{m}-f{config.future_threshold:.3g}-s{config.scratch_threshold:.3g}"
    if m == "dd":
        return f"dd-s{config.scratch_interval}-f{config.future_interval}"
    if m == "diffuser":
        return f"diffuser-s{config.scratch_interval}"
    return f"{m}-d{config.distance_threshold:.3g}"


def setting_labels(settings: Sequence[rp.ReplanConfig]) -> list[str]:
    """Distinct labels of settings: `setting_label`, extended where two labels collide.

    Where settings share a short label, each gets `-<field>=<value>` for every field in
    which the colliding settings differ (floats in full precision), so no two settings
    ever share a label and none is dropped.

    Raises:
      ValueError: two settings are identical (naming their positions and label).
    """
    labels = [setting_label(c) for c in settings]
    groups: dict[str, list[int]] = {}
    for i, label in enumerate(labels):
        groups.setdefault(label, []).append(i)
    out = list(labels)
    for label, idx in groups.items():
        if len(idx) < 2:
            continue
        cfgs = [settings[i] for i in idx]
        for a in range(len(idx)):
            for b in range(a + 1, len(idx)):
                if cfgs[a] == cfgs[b]:
                    raise ValueError(
                        f"settings {idx[a]} and {idx[b]} are identical ({label!r}); expected "
                        "distinct settings (e.g. two quantile pairs gave equal thresholds)."
                    )
        names = [f.name for f in dataclasses.fields(rp.ReplanConfig)]
        differ = [n for n in names if len({repr(getattr(c, n)) for c in cfgs}) > 1]
        for i, c in zip(idx, cfgs, strict=True):
            out[i] = label + "".join(f"-{n}={getattr(c, n)!r}" for n in differ)
    return out


class EvalResult(NamedTuple):
    """Output of `evaluate`.

    Attributes:
      records: one dict per (setting, seed, episode) with `RECORD_FIELDS`.
      logs: setting label -> numpy `rollout.EpisodeLog` with leading [S*E].
      settings: setting label -> ReplanConfig.
      timing: setting label -> {"compile_s", "run_s", "episodes"}.
      pairs: [S*E, 2] (seed, episode) of the logs' rows.
    """

    records: list[dict[str, Any]]
    logs: dict[str, rollout.EpisodeLog]
    settings: dict[str, rp.ReplanConfig]
    timing: dict[str, dict[str, float]]
    pairs: np.ndarray


def _score(env_name: str, returns: np.ndarray) -> np.ndarray:
    try:
        return np.asarray(scores.normalized_score(env_name, returns), np.float64)
    except ValueError:  # No D4RL reference (e.g. a toy env).
        return np.full(np.shape(returns), np.nan)


def _success(env_name: str, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(final [B], ever [B]) task success from logged obs [B, T, obs_dim]; NaN if no task."""
    name = envs.env_name_from_dataset(env_name)
    if name not in envs.MANIPULATION_ENVS:
        nan = np.full(obs.shape[0], np.nan)
        return nan, nan
    from rdm_jax.envs import manipulation

    return manipulation.success_from_obs(name, obs)


def _run_batched(compiled, params, keys, n: int, batch: int, keep_plans: int, progress):
    """Runs padded `keys` [m] in calls of `batch` episodes; the first `n` are real.

    Args:
      compiled: the runner compiled for [batch] keys.
      progress: (label, bar, compile_s) for the progress line; `bar` is a
        `progress.Progress` over all settings' episodes.

    Returns:
      (numpy EpisodeLog [n, ...] whose plans are kept for the first `keep_plans` episodes
      only, wall [n] seconds per episode = its call's time / `batch`).
    """
    parts, wall = [], np.zeros(keys.shape[0])
    for start in range(0, keys.shape[0], batch):
        t0 = time.perf_counter()
        log = jax.block_until_ready(compiled(params, keys[start : start + batch]))
        wall[start : start + batch] = (time.perf_counter() - t0) / batch
        log = jax.tree.map(np.asarray, log)
        parts.append(log._replace(plan=log.plan[: max(0, keep_plans - start)]))
        label, bar, compile_s = progress
        bar.advance(
            min(batch, n - start), f"[{label}: {wall.sum():.1f} s run, {compile_s:.1f} s compile]"
        )
    log = jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *parts)
    return log, wall[:n]


def evaluate(
    loaded: ckpt.LoadedPlanner,
    settings: Sequence[rp.ReplanConfig],
    eval_env: EvalEnv,
    seeds: Sequence[int],
    episodes_per_seed: int = 1,
    *,
    mode: str = "map",
    batch_size: int = 0,
    log_plans: bool = False,
    plan_episodes: int = 2,
    controller: str = "auto",
    model: model_lib.Planner | None = None,
) -> EvalResult:
    """Runs every setting on the same (seed, episode) keys, one compile per structure.

    Settings that differ only in their thresholds / intervals (equal `cfg.structure()`)
    share one planner and one compiled runner: the knobs travel traced in the params
    (`{**loaded.params, "knobs": cfg.knobs()}`). `timing[label]["compile_s"]` is the
    compile time for the first setting of each structure and 0 for the settings that
    reused its executable.

    Args:
      loaded: a checkpoint (`checkpoint.load_planner`).
      settings: distinct ReplanConfigs (labels from `setting_labels`).
      eval_env: from `make_eval_env`.
      seeds, episodes_per_seed: episode keys are fold_in(PRNGKey(seed), episode).
      mode: "map" (exact branch skipping) or "vmap" (lock-step; all branches execute).
      batch_size: episodes per compiled call (0: all). Progress is logged per call.
      log_plans: keep the plans of the first `plan_episodes` episodes in the logs, in
        observation space: `log.plan` is then [min(B, plan_episodes), T, H, obs_dim]
        (without log_plans it is [0, T, 0, 0]).
      controller: see `planner.make_planner`.
      model: networks to plan with (default `build_planner(loaded.config)`; tests pass
        hand-set models).

    Returns:
      EvalResult (records, logs and timing in the order of `settings`).
    """
    labels = setting_labels(settings)
    mc = loaded.config
    env = eval_env.env
    model_lib.check_env_dims(mc, env.observation_size, env.action_size)
    keys, pairs = episode_keys(seeds, episodes_per_seed)
    n = len(pairs)
    batch = batch_size if 0 < batch_size < n else n
    padded = rollout.pad_keys(keys, batch)
    model = model or model_lib.build_planner(mc)
    keep = plan_episodes if log_plans else 0
    last_use = {cfg.structure(): i for i, cfg in enumerate(settings)}
    built = {}  # structure -> (planner, compiled runner), dropped after its last setting
    records, logs, timing = [], {}, {}
    bar = progress_lib.Progress("evaluate", n * len(settings), "episodes")
    for i, (label, cfg) in enumerate(zip(labels, settings, strict=True)):
        structure = cfg.structure()
        params = {**loaded.params, "knobs": cfg.knobs()}
        compile_s = 0.0
        if structure not in built:
            planner = planner_lib.make_planner(
                model, loaded.normalizers, structure, controller=controller, log_plans=log_plans
            )
            runner = rollout.make_runner(
                env, planner, eval_env.episode_length, eval_env.goal_fn, mode=mode
            )
            t0 = time.perf_counter()
            built[structure] = (planner, runner.lower(params, padded[:batch]).compile())
            compile_s = time.perf_counter() - t0
        planner, compiled = built[structure]
        progress = (label, bar, compile_s)
        log, wall = _run_batched(compiled, params, padded, n, batch, keep, progress)
        if last_use[structure] == i:
            del built[structure]
        if log_plans:
            log = log._replace(plan=plans_in_obs_space(log.plan, loaded))
        logs[label] = log
        timing[label] = {"compile_s": compile_s, "run_s": float(wall.sum()), "episodes": n}
        records += episode_records(log, planner, mode, eval_env.name, label, pairs, wall)
    bar.close()
    return EvalResult(records, logs, dict(zip(labels, settings, strict=True)), timing, pairs)


def plans_in_obs_space(plans: np.ndarray, loaded: ckpt.LoadedPlanner) -> np.ndarray:
    """Normalized plans [..., H, D] -> unnormalized observation channels [..., H, obs_dim]."""
    mc = loaded.config
    obs = np.asarray(plans)[..., mc.obs_offset : mc.obs_offset + mc.obs_dim]
    return np.asarray(loaded.normalizers["observations"].unnormalize(jnp.asarray(obs)))


def episode_records(
    log: rollout.EpisodeLog,
    planner: planner_lib.PlannerFns,
    mode: str,
    env_name: str,
    label: str,
    pairs: np.ndarray,
    wall: np.ndarray,
) -> list[dict[str, Any]]:
    """One record per episode of a batched numpy log [B, T, ...] (see module docstring).

    Args:
      pairs: [B, 2] (seed, episode); wall: [B] seconds per episode (`wall_time_s`: the time
        of the batched call that ran the episode divided by that call's episode count).
    """
    summary = rollout.summarize(log, planner, mode)
    b = len(pairs)
    score = _score(env_name, summary.returns)
    success, success_ever = _success(env_name, log.obs)
    finite = np.isfinite(log.obs).all(axis=(1, 2)) & np.isfinite(log.reward).all(axis=1)
    records = []
    for i in range(b):
        rec = {
            "setting": label,
            "method": planner.replan_config.method,
            "seed": int(pairs[i, 0]),
            "episode": int(pairs[i, 1]),
            "return": float(summary.returns[i]),
            "normalized_score": float(score[i]),
            "success": float(success[i]),
            "success_ever": float(success_ever[i]),
            "length": int(summary.lengths[i]),
            "diffusion_steps": int(summary.forwards_needed[i]),
            # Per env step lived: episodes that fall early spend less, so budgets of methods
            # whose episodes last differently compare fairly only per step.
            "diffusion_steps_per_step": float(summary.forwards_needed[i])
            / max(int(summary.lengths[i]), 1),
            "plan_forwards": int(summary.plan_forwards[i]),
            "kl_forwards": int(summary.kl_forwards[i]),
            "forwards_executed": int(summary.forwards_executed[i]),
            "wall_time_s": float(wall[i]),
            "finite": bool(finite[i]),
        }
        for d, name in zip(rp.Decision, _DECISION_FIELDS, strict=True):
            rec[name] = int(summary.counts[i, int(d)])
        records.append({k: rec[k] for k in RECORD_FIELDS})
    return records


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    x = np.asarray(x, np.float64)
    if len(x) < 2:
        return float(x.mean()), math.nan
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x)))


def summarize(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per setting: `<metric>_mean` and `<metric>_se` over seeds for `SUMMARY_METRICS`.

    Episodes of one seed are averaged first, so the SE is over seeds (n = number of seeds).
    Rows keep the settings' first-seen order and carry setting, method, n_seeds, n_episodes.
    """
    order, groups = [], {}
    for r in records:
        if r["setting"] not in groups:
            order.append(r["setting"])
            groups[r["setting"]] = []
        groups[r["setting"]].append(r)
    rows = []
    for label in order:
        recs = groups[label]
        seeds = sorted({r["seed"] for r in recs})
        row = {
            "setting": label,
            "method": recs[0]["method"],
            "n_seeds": len(seeds),
            "n_episodes": len(recs),
        }
        for m in SUMMARY_METRICS:
            per_seed = [np.mean([r[m] for r in recs if r["seed"] == s]) for s in seeds]
            row[f"{m}_mean"], row[f"{m}_se"] = _mean_se(np.array(per_seed))
        rows.append(row)
    return rows


def calibration_starts(eval_env: EvalEnv, key: jax.Array, m: int):
    """M start states from env resets: (obs [M, obs_dim], goals [M, obs_dim] | None)."""
    if m < 1:
        raise ValueError(f"calibration needs >= 1 start state; got m={m}.")
    states = jax.jit(jax.vmap(eval_env.env.reset))(jax.random.split(key, m))
    goals = None if eval_env.goal_fn is None else jax.vmap(eval_env.goal_fn)(states)
    return states.obs, goals


def calibrate_thresholds(
    loaded: ckpt.LoadedPlanner,
    base: rp.ReplanConfig,
    obs: jax.Array,
    key: jax.Array,
    goals: jax.Array | None = None,
    *,
    future_quantile: float = 0.9,
    scratch_quantile: float = 0.99,
    scratch_margin: float = 1.0,
    model: model_lib.Planner | None = None,
) -> Calibration:
    """RDM thresholds from quantiles of the KL of fresh, exactly executed plans.

    From each of the M start states, plan from scratch, step once observing exactly the
    planned next state, and record the KL L_1 the planner computes (`planner.fresh_plan_kl`).
    Such plans went as planned, so thresholds above most of their KLs fire only when the
    execution leaves what the model finds likely: future = q(future_quantile), scratch =
    scratch_margin × q(scratch_quantile) (`replan.thresholds_from_kl`).

    Args:
      loaded: the checkpoint.
      base: a ReplanConfig whose kl_steps, temperature, guidance and n_scratch are used
        (the method is set to "rdm"; its thresholds are ignored).
      obs: [M, obs_dim] start states (env resets, `calibration_starts`, or dataset states).
      key: PRNG key of the fresh plans (use keys disjoint from the evaluation seeds).
      goals: [M, obs_dim] goals for goal-conditioned planners.
      model: networks (default `build_planner(loaded.config)`).

    Returns:
      Calibration, with forwards = M × (a scratch plan + one likelihood check).
    """
    # Infinite thresholds: the second step keeps its plan (no repair is computed).
    inf = math.inf
    cfg = dataclasses.replace(base, method="rdm", future_threshold=inf, scratch_threshold=inf)
    model = model or model_lib.build_planner(loaded.config)
    planner = planner_lib.make_planner(model, loaded.normalizers, cfg)
    kl = np.asarray(planner_lib.fresh_plan_kl(planner, loaded.params, obs, key, goals))
    future, scratch = rp.thresholds_from_kl(kl, future_quantile, scratch_quantile, scratch_margin)
    scratch_fw = int(planner.branch_forwards[cfg.branches.index(rp.Decision.SCRATCH)])
    forwards = int(obs.shape[0]) * (scratch_fw + planner.kl_forwards)
    return Calibration(future, scratch, kl, forwards, "fresh")


def thresholds_for_quantiles(
    kl: np.ndarray, quantiles: Sequence[tuple[float, float]], scratch_margin: float = 1.0
) -> list[tuple[float, float]]:
    """(future, scratch) thresholds for each (future_quantile, scratch_quantile) pair."""
    return [rp.thresholds_from_kl(kl, fq, sq, scratch_margin) for fq, sq in quantiles]


def sweep_settings(
    base: rp.ReplanConfig | Mapping[str, rp.ReplanConfig],
    *,
    rdm_thresholds: Sequence[tuple[float, float]] = (),
    rpdm_thresholds: Sequence[tuple[float, float]] = (),
    dd_intervals: Sequence[tuple[int, int]] = (),
    diffuser_intervals: Sequence[int] = (),
    sdm_thresholds: Sequence[float] = (),
    rdm_n_future: Sequence[int] = (),
    rdm_periodic_scratch: Sequence[bool] = (),
) -> list[rp.ReplanConfig]:
    """The grid of a diffusion-budget sweep, one ReplanConfig per point.

    Args:
      base: shared settings (N_s, N_f, I, temperature, guidance, ...), or a mapping
        method -> ReplanConfig (per-method bases, e.g. with method-specific overrides).
      rdm_thresholds, rpdm_thresholds: (future, scratch) threshold pairs.
      dd_intervals: (scratch_interval, future_interval) pairs.
      diffuser_intervals: scratch intervals (0 = open loop).
      sdm_thresholds: state-distance thresholds.
      rdm_n_future: N_f values of the RDM points (each threshold pair × each N_f; empty =
        the base's N_f).
      rdm_periodic_scratch: periodic-scratch settings of the RDM points (the ablation of
        Algorithm 1's (t+1) mod H = 0; each threshold pair × N_f × setting; empty = the
        base's).

    Returns:
      ReplanConfigs, all of them (`setting_labels` names them distinctly).

    Raises:
      ValueError: the grid is empty, or two points are the same setting (e.g. two quantile
        pairs that calibrated to equal thresholds): no point is dropped silently.
    """
    n_futures = [dict(n_future=int(n)) for n in rdm_n_future] or [{}]
    periodic = [dict(periodic_scratch=bool(p)) for p in rdm_periodic_scratch] or [{}]
    grid = [
        *(
            dict(method="rdm", future_threshold=f, scratch_threshold=s, **nf, **ps)
            for ps in periodic
            for nf in n_futures
            for f, s in rdm_thresholds
        ),
        *(dict(method="rpdm", future_threshold=f, scratch_threshold=s) for f, s in rpdm_thresholds),
        *(dict(method="dd", scratch_interval=s, future_interval=f) for s, f in dd_intervals),
        *(dict(method="diffuser", scratch_interval=s) for s in diffuser_intervals),
        *(dict(method="sdm", distance_threshold=d) for d in sdm_thresholds),
    ]
    out = []
    for point in grid:
        b = base[point["method"]] if isinstance(base, Mapping) else base
        out.append(dataclasses.replace(b, **point))
    if not out:
        raise ValueError("The sweep grid is empty; expected at least one setting.")
    setting_labels(out)  # raises on two identical points
    return out
