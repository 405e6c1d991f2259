"""Diffuser / Decision-Diffuser training windows over padded episodes.

`make_sequence_dataset` (host, numpy) splits a `TransitionData` into episodes, computes
discounted returns-to-go, fits the normalizers and stores padded episodes on device;
`sample_batch` (pure, jittable) draws windows of `horizon` steps uniformly over the
window index table.

Padding: after an episode ends its LAST observation is repeated (edge padding) and the
action is the zero action. Diffuser pads with zeros, which puts a physically impossible
"teleport to the origin" inside windows that overlap an episode end. A repeated final
state is what RDM's future-context replanning feeds the model ("drop the executed states,
repeat the last one to fill the horizon"). Where the observation holds velocities, a
repeated state is a rest only with its velocities zeroed: `rest_dims` names those
channels, set to 0 (raw units) on every padded step. Without it, a Maze2D segment that
ends at the goal at speed pads into "standing still at speed", the planner learns such
tails, and the PD tracker, which follows planned velocities, pushes the agent off the
goal (docs/design.md, "Data"). `Batch.valid` marks the real steps.

Decisions that differ from the Diffuser / DD code, all deliberate:
- With padding, a window may start at any real step of an episode (Diffuser stops
  `horizon` steps before max_path_length, and its `range` drops the last start).
  Without padding, every fully-inside start 0..len-H is used (Diffuser drops len-H).
- Padded episodes are only as long as needed: L = longest kept episode (+ H - 1 with
  padding), not max_path_length (Maze2D's 40000 would cost GBs).
- Returns-to-go are computed on the full episode, then the episode is truncated to
  max_path_length: the value of a state does not depend on where we cut storage.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from scipy import signal

from rdm_jax.data.normalizers import NORMALIZERS, Normalizer, fit_normalizer
from rdm_jax.data.transitions import TransitionData, episode_bounds
from rdm_jax.enums import Segmentation, parse

_LOG = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class SequenceConfig:
    """Static windowing config (hashable; lives as a static field of SequenceDataset)."""

    # H, window length in env steps (paper: 64 locomotion, 128 U-Maze, 256 Medium/Large).
    horizon: int
    # Episodes longer than this keep their first max_path_length steps (a warning logs
    # how many were cut). D4RL locomotion: 1000.
    max_path_length: int
    # True: windows may run past an episode's end into edge padding (last state
    # repeated, zero action). False: windows lie fully inside an episode; shorter
    # episodes are dropped.
    use_padding: bool = True
    # gamma of the returns-to-go.
    discount: float = 0.99
    # Returns-to-go are divided by this (Decision Diffuser hopper: 400).
    returns_scale: float = 1.0
    # Added to the reward of every step with terminals=True (a true termination, e.g.
    # the hopper fell); timeouts get nothing.
    termination_penalty: float = -100.0
    # True: trajectory channels = concat(actions, observations) (Diffuser). False:
    # observations only (Decision Diffuser; actions come from inverse dynamics).
    include_actions: bool = False
    # "gaussian" | "limits" | "cdf", fitted separately to observations and actions.
    normalizer: str = "limits"
    # Maze2D: plans are conditioned on the window's last state, inpainted at position
    # H-1. Read by training/planning code; `Batch.goals` always carries that state.
    goal_conditioned: bool = False
    # Observation channels set to 0 (raw units, before normalizing) on padded steps, so
    # the padded tail is a state at rest: the velocity channels (Maze2D: (2, 3), qvel).
    # () = plain edge padding (every channel of the last state repeated).
    rest_dims: tuple[int, ...] = ()
    # Where episodes end (`enums.Segmentation`): "timeouts" (the file's terminals /
    # timeouts) or, for Maze2D, "eval_goal" (Diffuser's `maze2d_set_terminals`: where the
    # mass leaves the evaluation goal; applied by `maze_segments.segment_at_eval_goal` before
    # the windows are made, since it needs the layout).
    segmentation: str = "timeouts"

    def to_dict(self) -> dict:
        """JSON-serializable dict (as the checkpoint metadata stores it: lists, not tuples)."""
        d = dataclasses.asdict(self)
        d["rest_dims"] = list(self.rest_dims)
        return d

    def __post_init__(self):
        object.__setattr__(self, "rest_dims", tuple(int(d) for d in self.rest_dims))
        seg = parse(Segmentation, self.segmentation, "segmentation")
        object.__setattr__(self, "segmentation", seg.value)
        if any(d < 0 for d in self.rest_dims) or len(set(self.rest_dims)) != len(self.rest_dims):
            raise ValueError(
                f"rest_dims={self.rest_dims}; expected distinct observation channels >= 0."
            )
        if self.horizon < 1 or self.max_path_length < 1:
            raise ValueError(
                f"horizon={self.horizon}, max_path_length={self.max_path_length}; "
                "expected both >= 1."
            )
        if not self.use_padding and self.horizon > self.max_path_length:
            raise ValueError(
                f"horizon={self.horizon} > max_path_length={self.max_path_length} with "
                "use_padding=False: no window can fit; expected horizon <= max_path_length "
                "or use_padding=True."
            )
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"discount={self.discount}; expected 0 < discount <= 1.")
        if self.returns_scale <= 0:
            raise ValueError(f"returns_scale={self.returns_scale}; expected > 0.")
        if self.normalizer not in NORMALIZERS:
            raise ValueError(
                f"unknown normalizer {self.normalizer!r}; expected one of {sorted(NORMALIZERS)}."
            )


class Batch(NamedTuple):
    """One batch of training windows (normalized)."""

    trajectories: jax.Array  # [B, H, D]: D = act + obs (include_actions) or obs.
    observations: jax.Array  # [B, H, obs_dim]
    actions: jax.Array  # [B, H, act_dim]
    returns: jax.Array  # [B, 1] returns-to-go at the window start, already / returns_scale.
    goals: jax.Array  # [B, obs_dim] the window's last observation (Maze2D goal).
    valid: jax.Array  # [B, H] bool, True on real (unpadded) steps.


@struct.dataclass
class SequenceDataset:
    """Padded, normalized episodes on device plus the window index table."""

    observations: jax.Array  # [E, L, obs_dim] normalized; edge-padded after the end.
    actions: jax.Array  # [E, L, act_dim] normalized; normalized zero action after the end.
    returns_to_go: jax.Array  # [E, L] discounted, / returns_scale; 0 after the end.
    lengths: jax.Array  # [E] int32, real steps per (truncated) episode.
    indices: jax.Array  # [M, 2] int32 (episode, start) of every window.
    obs_normalizer: Normalizer
    act_normalizer: Normalizer
    config: SequenceConfig = struct.field(pytree_node=False)

    @property
    def num_windows(self) -> int:
        """M, the number of windows."""
        return int(self.indices.shape[0])

    @property
    def obs_dim(self) -> int:
        """Observation dimension."""
        return int(self.observations.shape[-1])

    @property
    def act_dim(self) -> int:
        """Action dimension."""
        return int(self.actions.shape[-1])

    @property
    def transition_dim(self) -> int:
        """D, channels of `Batch.trajectories`."""
        return self.obs_dim + (self.act_dim if self.config.include_actions else 0)


def discounted_returns_to_go(rewards: np.ndarray, discount: float) -> np.ndarray:
    """R_t = sum_{k >= t} discount^(k-t) r_k for one episode: [T] -> [T] float64."""
    rewards = np.asarray(rewards, dtype=np.float64)
    return signal.lfilter([1.0], [1.0, -discount], rewards[::-1])[::-1]


def _window_starts(lengths: np.ndarray, horizon: int, use_padding: bool) -> np.ndarray:
    """[M, 2] (episode, start): every start in [0, len) with padding, [0, len-H] without."""
    counts = lengths if use_padding else np.maximum(lengths - horizon + 1, 0)
    episode = np.repeat(np.arange(len(lengths)), counts)
    first = np.cumsum(counts) - counts  # Index of each episode's first window.
    start = np.arange(int(counts.sum())) - np.repeat(first, counts)
    return np.stack([episode, start], axis=1).astype(np.int32)


def make_sequence_dataset(data: TransitionData, config: SequenceConfig) -> SequenceDataset:
    """Builds padded episodes, returns-to-go, normalizers and the window table.

    Args:
      data: flat transitions; episodes end at terminals or timeouts (`episode_bounds`).
      config: the windowing config.

    Returns:
      SequenceDataset on the default device.

    Raises:
      ValueError: no window fits (use_padding=False and every episode is shorter than
        the horizon).
    """
    horizon = config.horizon
    bounds = episode_bounds(data.terminals, data.timeouts)  # [E0, 2]
    rewards = data.rewards.astype(np.float64) + config.termination_penalty * data.terminals
    full_lengths = bounds[:, 1] - bounds[:, 0]
    n_cut = int(np.sum(full_lengths > config.max_path_length))
    if n_cut:
        _LOG.warning(
            "%d of %d episodes are longer than max_path_length=%d and were truncated "
            "(longest: %d steps).",
            n_cut,
            len(bounds),
            config.max_path_length,
            int(full_lengths.max()),
        )
    lengths = np.minimum(full_lengths, config.max_path_length)
    keep = np.ones(len(bounds), dtype=bool) if config.use_padding else lengths >= horizon
    if not keep.any():
        raise ValueError(
            f"no window fits: the longest episode has {int(lengths.max())} steps, horizon="
            f"{horizon}, use_padding=False; expected an episode of >= horizon steps."
        )
    if not keep.all():
        _LOG.warning(
            "dropped %d of %d episodes shorter than horizon=%d (use_padding=False).",
            int((~keep).sum()),
            len(bounds),
            horizon,
        )
    bounds, lengths = bounds[keep], lengths[keep]
    num_ep = len(bounds)
    pad_len = int(lengths.max()) + (horizon - 1 if config.use_padding else 0)

    # Flat index of step t of episode e, clamped to the episode's last real step.
    steps = np.arange(pad_len)[None, :]  # [1, L]
    flat = bounds[:, :1] + np.minimum(steps, lengths[:, None] - 1)  # [E, L]
    real = steps < lengths[:, None]  # [E, L]
    kept_steps = flat[real]  # [sum(lengths)] flat indices of the kept real steps.

    obs_norm = fit_normalizer(config.normalizer, data.observations[kept_steps])
    act_norm = fit_normalizer(config.normalizer, data.actions[kept_steps])
    bad = [d for d in config.rest_dims if d >= data.obs_dim]
    if bad:
        raise ValueError(
            f"rest_dims {bad} are not observation channels; expected channels in "
            f"[0, {data.obs_dim})."
        )
    raw = np.asarray(data.observations, np.float32)[flat]  # [E, L, obs], edge-padded
    if config.rest_dims:  # padded steps at rest: their velocity channels zeroed
        dims = list(config.rest_dims)
        raw[..., dims] = np.where(real[..., None], raw[..., dims], 0.0)
    observations = np.asarray(obs_norm.normalize(raw))  # [E, L, obs]
    zero_action = np.asarray(act_norm.normalize(np.zeros(data.act_dim, np.float32)))
    actions = np.where(
        real[..., None], np.asarray(act_norm.normalize(data.actions))[flat], zero_action
    )  # [E, L, act]

    returns_to_go = np.zeros((num_ep, pad_len), dtype=np.float64)
    for e, ((start, end), length) in enumerate(zip(bounds, lengths, strict=True)):
        rtg = discounted_returns_to_go(rewards[start:end], config.discount)
        returns_to_go[e, :length] = rtg[:length]
    returns_to_go /= config.returns_scale

    return SequenceDataset(
        observations=jnp.asarray(observations, jnp.float32),
        actions=jnp.asarray(actions, jnp.float32),
        returns_to_go=jnp.asarray(returns_to_go, jnp.float32),
        lengths=jnp.asarray(lengths, jnp.int32),
        indices=jnp.asarray(_window_starts(lengths, horizon, config.use_padding)),
        obs_normalizer=obs_norm,
        act_normalizer=act_norm,
        config=config,
    )


@functools.partial(jax.jit, static_argnames="batch_size")
def sample_batch(dataset: SequenceDataset, key: jax.Array, batch_size: int) -> Batch:
    """Draws `batch_size` windows uniformly (with replacement) over `dataset.indices`.

    Pure; jitted here with `batch_size` static (one compile per dataset shape and batch
    size; op-by-op it costs seconds). Usable inside other jitted code. Same key => same
    batch.

    Returns:
      Batch with arrays [B, H, ...] (see `Batch`).
    """
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r}; expected a positive Python int.")
    horizon = dataset.config.horizon
    window = jax.random.randint(key, (batch_size,), 0, dataset.indices.shape[0])  # [B]
    episode, start = dataset.indices[window, 0], dataset.indices[window, 1]  # [B], [B]
    steps = start[:, None] + jnp.arange(horizon)[None, :]  # [B, H]
    observations = dataset.observations[episode[:, None], steps]  # [B, H, obs]
    actions = dataset.actions[episode[:, None], steps]  # [B, H, act]
    if dataset.config.include_actions:
        trajectories = jnp.concatenate([actions, observations], axis=-1)
    else:
        trajectories = observations
    return Batch(
        trajectories=trajectories,
        observations=observations,
        actions=actions,
        returns=dataset.returns_to_go[episode, start][:, None],
        goals=observations[:, -1],
        valid=steps < dataset.lengths[episode][:, None],
    )
