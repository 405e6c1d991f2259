"""Transition datasets in memory: `TransitionData`, its validation and episode bounds.

A `TransitionData` holds numpy arrays in the D4RL layout (`observations [N, obs]`,
`actions [N, act]`, `rewards [N]`, `terminals [N]`, `timeouts [N]`, optional
`next_observations [N, obs]` and per-step `infos`) plus scalar `metadata`; construction
checks them with `validate_arrays`. Files of this layout are read and written by `d4rl`.
"""

from __future__ import annotations

import dataclasses

import numpy as np


class InvalidDatasetError(ValueError):
    """A dataset file or array set that does not satisfy the D4RL layout."""


@dataclasses.dataclass(frozen=True, eq=False)
class TransitionData:
    """A flat transition dataset in the D4RL layout (numpy, host memory).

    Construction validates shapes, dtypes and finiteness and casts to the stored dtypes.
    """

    observations: np.ndarray  # [N, obs_dim] float32
    actions: np.ndarray  # [N, act_dim] float32
    rewards: np.ndarray  # [N] float32
    terminals: np.ndarray  # [N] bool: true environment terminations.
    timeouts: np.ndarray  # [N] bool: time-limit truncations.
    next_observations: np.ndarray | None = None  # [N, obs_dim] float32, optional.
    infos: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # each [N, ...]
    metadata: dict[str, str | int | float] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        fields = validate_arrays(
            "TransitionData",
            observations=self.observations,
            actions=self.actions,
            rewards=self.rewards,
            terminals=self.terminals,
            timeouts=self.timeouts,
            next_observations=self.next_observations,
            infos=self.infos,
        )
        for name, value in fields.items():
            object.__setattr__(self, name, value)
        for key, value in self.metadata.items():
            if not isinstance(value, str | int | float):
                raise InvalidDatasetError(
                    f"TransitionData: metadata[{key!r}] = {value!r} has type "
                    f"{type(value).__name__}; expected str, int or float."
                )
        object.__setattr__(self, "metadata", dict(self.metadata))

    @property
    def num_transitions(self) -> int:
        """N, the number of transitions."""
        return int(self.observations.shape[0])

    @property
    def obs_dim(self) -> int:
        """Observation dimension."""
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        """Action dimension."""
        return int(self.actions.shape[1])


def _as_flags(source: str, key: str, x: np.ndarray) -> np.ndarray:
    """Bool or 0/1-valued numeric [N] array -> bool [N]."""
    x = np.asarray(x)
    if x.ndim == 2 and x.shape[1] == 1:
        x = x[:, 0]
    if x.ndim != 1:
        raise InvalidDatasetError(f"{source}: '{key}' has shape {x.shape}; expected [N].")
    if x.dtype == np.bool_:
        return x
    bad = np.flatnonzero((x != 0) & (x != 1))
    if bad.size:
        raise InvalidDatasetError(
            f"{source}: '{key}' must be bool or 0/1, found {x[bad[0]].item()!r} at index {bad[0]}."
        )
    return x != 0


def _check_finite(source: str, key: str, x: np.ndarray) -> None:
    if np.issubdtype(x.dtype, np.floating):
        bad = ~np.isfinite(x)
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            raise InvalidDatasetError(
                f"{source}: '{key}' contains {x[index].item()!r} at index {index}; "
                "expected finite values."
            )


def validate_arrays(
    source: str,
    *,
    observations,
    actions,
    rewards,
    terminals,
    timeouts,
    next_observations=None,
    infos=None,
    obs_dim: int | None = None,
    act_dim: int | None = None,
) -> dict:
    """Checks and casts D4RL arrays; errors name `source`, the key and the bad value.

    Returns:
      dict with the `TransitionData` array fields: observations/actions/rewards/
      next_observations float32, terminals/timeouts bool, infos dict.

    Raises:
      InvalidDatasetError (a ValueError): wrong rank, mismatched lengths, empty, NaN/inf,
        non-0/1 flags, or dims different from `obs_dim` / `act_dim` when given.
    """
    obs = np.asarray(observations, dtype=np.float32)
    act = np.asarray(actions, dtype=np.float32)
    rew = np.asarray(rewards, dtype=np.float32)
    if rew.ndim == 2 and rew.shape[1] == 1:
        rew = rew[:, 0]
    for key, x, ndim in (("observations", obs, 2), ("actions", act, 2), ("rewards", rew, 1)):
        if x.ndim != ndim:
            raise InvalidDatasetError(
                f"{source}: '{key}' has shape {x.shape}; expected {ndim} dims "
                f"({'[N, dim]' if ndim == 2 else '[N]'})."
            )
    arrays = {"observations": obs, "actions": act, "rewards": rew}
    arrays["terminals"] = _as_flags(source, "terminals", terminals)
    arrays["timeouts"] = _as_flags(source, "timeouts", timeouts)
    nxt = None
    if next_observations is not None:
        nxt = np.asarray(next_observations, dtype=np.float32)
        arrays["next_observations"] = nxt
    infos = {k: np.asarray(v) for k, v in (infos or {}).items()}
    for k, v in infos.items():
        if v.ndim == 0:
            raise InvalidDatasetError(f"{source}: 'infos/{k}' is a scalar; expected [N, ...].")
        arrays[f"infos/{k}"] = v
    lengths = {k: int(v.shape[0]) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        listing = ", ".join(f"{k}={n}" for k, n in lengths.items())
        raise InvalidDatasetError(
            f"{source}: arrays have different lengths ({listing}); expected one length N."
        )
    if lengths["observations"] == 0:
        raise InvalidDatasetError(f"{source}: dataset is empty (0 transitions).")
    if nxt is not None and nxt.shape[1:] != obs.shape[1:]:
        raise InvalidDatasetError(
            f"{source}: 'next_observations' has shape {nxt.shape}; expected {obs.shape}."
        )
    for key, want, got in (
        ("observations", obs_dim, obs.shape[1]),
        ("actions", act_dim, act.shape[1]),
    ):
        if want is not None and got != want:
            raise InvalidDatasetError(
                f"{source}: '{key}' has dim {got}; expected {want} (shape {arrays[key].shape})."
            )
    for key, x in arrays.items():
        _check_finite(source, key, x)
    return {
        "observations": obs,
        "actions": act,
        "rewards": rew,
        "terminals": arrays["terminals"],
        "timeouts": arrays["timeouts"],
        "next_observations": nxt,
        "infos": infos,
    }


def episode_bounds(terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Episode [start, end) index pairs; an episode ends at a terminal or a timeout.

    Args:
      terminals: [N] bool (or 0/1).
      timeouts: [N] bool (or 0/1).

    Returns:
      [E, 2] int64 (start, end exclusive), covering 0..N in order. The last index always
      ends an episode, even if neither flag is set there.
    """
    terminals, timeouts = np.asarray(terminals), np.asarray(timeouts)
    if terminals.ndim != 1 or terminals.shape != timeouts.shape or terminals.size == 0:
        raise ValueError(
            f"terminals {terminals.shape} and timeouts {timeouts.shape}: expected the same "
            "non-empty [N] shape."
        )
    done = (terminals != 0) | (timeouts != 0)
    done[-1] = True
    ends = np.flatnonzero(done) + 1
    starts = np.concatenate([[0], ends[:-1]])
    return np.stack([starts, ends], axis=1).astype(np.int64)
