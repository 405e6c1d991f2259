"""D4RL-layout HDF5 datasets: validated loading (D4RL, Minari, ours) and atomic writing.

Layout (D4RL): top-level datasets `observations [N, obs]`, `actions [N, act]`,
`rewards [N]`, `terminals [N]`, `timeouts [N]` (bool or 0/1 float), optional
`next_observations [N, obs]`, a group `infos/*` of per-step arrays (e.g. `infos/goal
[N, 2]` in Maze2D) and a group `metadata`. Real D4RL files (v1+) also have a `metadata`
group (scalar datasets such as `metadata/algorithm` plus policy weights), so our own files
are recognised by root attributes instead: `rdm_jax_format` is written when the file is
created and `rdm_jax_complete` last; a file with the first and not the second is rejected.

Writes go to `.<name>.tmp-<pid>` in the target directory (a name `load_d4rl` refuses),
are flushed and fsynced, then `os.replace`d onto the final path, so a killed run never
leaves a loadable partial file at the final path.

Before HDF5 opens a file, `load_d4rl` checks it against its dataset card (`rdm_jax.data.card`
writes `<file>.card.json` with the file's size and SHA-256; `check_against_card` finds the
card beside the file or under the repository's `results/datasets/` and refuses a truncated
or swapped file by name, with the card's size and SHA-256 and the file's); HDF5's own errors
on a file without a card are re-raised as `InvalidDatasetError` naming the file.

The in-memory `TransitionData` and its checks (`validate_arrays`) are in `transitions`.
"""

from __future__ import annotations

import json
import logging
import os
import re

import h5py
import numpy as np

from rdm_jax import integrity, provenance
from rdm_jax.data.transitions import (
    InvalidDatasetError,
    TransitionData,
    _as_flags,
    validate_arrays,
)

_LOG = logging.getLogger(__name__)

FORMAT_ATTR = "rdm_jax_format"  # Root attribute written first; marks our own files.
FORMAT_VERSION = 1
COMPLETE_ATTR = "rdm_jax_complete"  # Root attribute written last (value 1).
REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
_TMP_NAME = re.compile(r"^\..+\.tmp-\d+$")
_MINARI_EPISODE = re.compile(r"^episode_(\d+)$")
CARD_SUFFIX = ".card.json"  # `<dataset file>.card.json`: the card beside a file (`card`)
# Cards of the datasets behind the committed results, by dataset file stem.
RESULTS_CARDS = os.path.join(provenance.REPO_ROOT, "results", "datasets")


class DatasetMismatchError(InvalidDatasetError):
    """A dataset file whose size or SHA-256 differs from what its card records."""


# ---------------------------------------------------------------- writing


def _write_array(f: h5py.File, key: str, x: np.ndarray) -> None:
    """One dataset (a seam: tests make it fail midway to simulate an interrupted write)."""
    f.create_dataset(key, data=x)


def write_d4rl(path: str | os.PathLike, data: TransitionData) -> None:
    """Writes `data` to `path` in the D4RL layout, atomically.

    The file is built as `.<name>.tmp-<pid>` next to `path` (removed on any exception,
    KeyboardInterrupt included), fsynced, and moved onto `path` with `os.replace`. An
    existing file at `path` stays intact until the replace.

    Raises:
      FileNotFoundError: the target directory does not exist.
    """
    arrays = {
        "observations": data.observations,
        "actions": data.actions,
        "rewards": data.rewards,
        "terminals": data.terminals,
        "timeouts": data.timeouts,
    }
    if data.next_observations is not None:
        arrays["next_observations"] = data.next_observations
    arrays.update({f"infos/{k}": v for k, v in data.infos.items()})
    with integrity.atomic_path(path, fsync=True) as tmp, h5py.File(tmp, "w") as f:
        f.attrs[FORMAT_ATTR] = FORMAT_VERSION
        for key, x in arrays.items():
            _write_array(f, key, x)
        meta = f.create_group("metadata")
        for key, value in data.metadata.items():
            meta.attrs[key] = value
        f.flush()
        f.attrs[COMPLETE_ATTR] = 1


# ---------------------------------------------------------------- reading


def find_card(dataset_path: str | os.PathLike, results_cards: str = RESULTS_CARDS) -> str | None:
    """The card of a dataset file: `<file>.card.json`, else `<results_cards>/<stem>.card.json`.

    `stem` is the file name without its extension (`hopper-medium-replay.hdf5` ->
    `results/datasets/hopper-medium-replay.card.json`). None if neither exists.
    """
    path = os.fspath(dataset_path)
    beside = path + CARD_SUFFIX
    if os.path.isfile(beside):
        return beside
    stem = os.path.splitext(os.path.basename(path))[0]
    shared = os.path.join(results_cards, stem + CARD_SUFFIX)
    return shared if os.path.isfile(shared) else None


def check_against_card(
    dataset_path: str | os.PathLike, results_cards: str = RESULTS_CARDS
) -> str | None:
    """Refuses a dataset file whose size or SHA-256 differs from its card's ("file").

    Reads only the file's bytes (the size first, then the digest), never HDF5, so a
    truncated or swapped file is named before h5py sees it.

    Returns:
      The card's path if the card records the file and the file matches; None when there is
      no card (`find_card`) or the card does not record the file's size and digest.

    Raises:
      DatasetMismatchError (an InvalidDatasetError): the file differs from its card; the
        message names the file, the card, and the expected and actual size / SHA-256.
      InvalidDatasetError: the card is not readable JSON.
    """
    path = os.fspath(dataset_path)
    card = find_card(path, results_cards)
    if card is None:
        return None
    try:
        with open(card) as f:
            recorded = json.load(f).get("file")
    except (OSError, ValueError, AttributeError) as e:
        raise DatasetMismatchError(
            f"{path}: its card {card} is not a readable JSON object ({e}); expected the card "
            "written by rdm_jax.data.card.write_card. Rewrite or remove the card."
        ) from e
    if not isinstance(recorded, dict) or "size" not in recorded or "sha256" not in recorded:
        return None
    want_size, want_sha = int(recorded["size"]), str(recorded["sha256"])
    hint = (
        "The file is truncated, damaged or another file than the card describes; regenerate "
        "it (experiments/make_dataset.py) or, for a file that is meant to differ, remove or "
        "rewrite its card."
    )
    size = os.path.getsize(path)
    if size != want_size:
        raise DatasetMismatchError(
            f"{path} has {size} bytes, but its card {card} records {want_size} bytes "
            f"(SHA-256 {want_sha}). {hint}"
        )
    sha = integrity.sha256_file(path)
    if sha != want_sha:
        raise DatasetMismatchError(
            f"{path} has SHA-256 {sha}, but its card {card} records {want_sha} (size "
            f"{want_size} bytes, equal). {hint}"
        )
    return card


def _scalar(value):
    """HDF5 attribute / scalar dataset value -> str | int | float, or None if not scalar."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, str):
        return value
    value = np.asarray(value)
    if value.shape != ():
        return None
    if value.dtype.kind in "SO":
        item = value.item()
        return item.decode("utf-8", errors="replace") if isinstance(item, bytes) else str(item)
    if value.dtype.kind in "biuf":
        return value.item()
    return None


def _scalar_items(items) -> dict:
    """(key, value) pairs -> {key: str | int | float}, dropping non-scalar values."""
    out = {}
    for key, value in items:
        if (v := _scalar(value)) is not None:
            out[key] = v
    return out


def _read_metadata(f: h5py.File, root_attrs: bool) -> dict:
    """Scalar attrs/datasets of `metadata` (arrays such as D4RL's policy weights skipped).

    With `root_attrs`, the file's root attributes are included (Minari keeps its dataset
    metadata there).
    """
    meta = _scalar_items(f.attrs.items()) if root_attrs else {}
    group = f.get("metadata")
    if isinstance(group, h5py.Group):
        meta.update(_scalar_items(group.attrs.items()))
        scalars = [
            (k, v[()]) for k, v in group.items() if isinstance(v, h5py.Dataset) and v.shape == ()
        ]
        meta.update(_scalar_items(scalars))
    return meta


def _leaves(group: h5py.Group) -> dict[str, np.ndarray]:
    """All datasets below `group`, keyed by their path relative to it ('a/b')."""
    out = {}
    group.visititems(
        lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None
    )
    return out


def _get_dataset(f: h5py.Group, key: str, path: str) -> np.ndarray:
    item = f.get(key)
    if not isinstance(item, h5py.Dataset):
        present = sorted(f.keys())
        raise InvalidDatasetError(
            f"{path}: missing dataset '{key}' (present keys: {present}); expected the D4RL "
            f"keys {list(REQUIRED_KEYS)} + 'timeouts'."
        )
    return item[()]


def _read_d4rl_layout(f: h5py.File, path: str) -> dict:
    arrays = {key: _get_dataset(f, key, path) for key in REQUIRED_KEYS}
    if "timeouts" in f:
        arrays["timeouts"] = _get_dataset(f, "timeouts", path)
    else:  # D4RL v0 files have no timeouts; episodes then end only at terminals.
        _LOG.warning("%s: no 'timeouts' dataset; treating every step as not timed out.", path)
        arrays["timeouts"] = np.zeros(arrays["terminals"].shape[0], dtype=bool)
    if "next_observations" in f:
        arrays["next_observations"] = _get_dataset(f, "next_observations", path)
    infos = f.get("infos")
    arrays["infos"] = _leaves(infos) if isinstance(infos, h5py.Group) else {}
    return arrays


def _read_minari_layout(f: h5py.File, path: str, names: list[str]) -> dict:
    """Minari `episode_{i}` groups (observations T+1, actions/rewards/flags T) -> flat."""
    parts = {k: [] for k in ("observations", "next_observations", "actions", "rewards")}
    parts.update(terminals=[], timeouts=[], infos=[])
    for name in sorted(names, key=lambda n: int(_MINARI_EPISODE.match(n).group(1))):
        ep, where = f[name], f"{path}:{name}"
        obs, infos = ep.get("observations"), {}
        if isinstance(obs, h5py.Group):  # Dict observation space (e.g. PointMaze).
            if "observation" not in obs:
                raise InvalidDatasetError(
                    f"{where}: dict observations with keys {sorted(obs.keys())}; expected an "
                    "'observation' key."
                )
            if "desired_goal" in obs:
                infos["goal"] = obs["desired_goal"][()]
            obs = obs["observation"]
        obs = _get_dataset(ep, "observations", where) if obs is None else obs[()]
        act = _get_dataset(ep, "actions", where)
        steps = act.shape[0]
        if obs.shape[0] != steps + 1:
            raise InvalidDatasetError(
                f"{where}: observations has length {obs.shape[0]}, actions {steps}; expected "
                "len(observations) = len(actions) + 1 (Minari stores the final observation)."
            )
        term = _as_flags(where, "terminations", _get_dataset(ep, "terminations", where))
        trunc = _as_flags(where, "truncations", _get_dataset(ep, "truncations", where)).copy()
        if steps and not (term[-1] or trunc[-1]):
            trunc[-1] = True  # Keep the episode boundary in the flat layout.
        if isinstance(ep.get("infos"), h5py.Group):
            infos.update(_leaves(ep["infos"]))
        for key, v in list(infos.items()):
            if v.ndim == 0 or v.shape[0] not in (steps, steps + 1):
                del infos[key]  # Not a per-step array.
            else:
                infos[key] = v[:steps]
        parts["observations"].append(obs[:-1])
        parts["next_observations"].append(obs[1:])
        parts["actions"].append(act)
        parts["rewards"].append(_get_dataset(ep, "rewards", where))
        parts["terminals"].append(term)
        parts["timeouts"].append(trunc)
        parts["infos"].append(infos)
    ep_infos = parts.pop("infos")
    common = set.intersection(*(set(i) for i in ep_infos))  # Keys every episode has.
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    arrays["infos"] = {k: np.concatenate([i[k] for i in ep_infos]) for k in sorted(common)}
    return arrays


def _read_file(path: str) -> tuple[dict, dict]:
    """(arrays, metadata) of an HDF5 file in the D4RL or Minari layout (unvalidated)."""
    with h5py.File(path, "r") as f:
        if FORMAT_ATTR in f.attrs and f.attrs.get(COMPLETE_ATTR, 0) != 1:
            raise InvalidDatasetError(
                f"{path}: incomplete rdm_jax dataset (attribute '{COMPLETE_ATTR}' missing); "
                "expected a file finished by write_d4rl. Regenerate it."
            )
        episodes = [k for k in f if _MINARI_EPISODE.match(k)]
        minari = bool(episodes) and "observations" not in f
        if minari:
            arrays = _read_minari_layout(f, path, episodes)
        else:
            arrays = _read_d4rl_layout(f, path)
        return arrays, _read_metadata(f, root_attrs=minari)


def load_d4rl(
    path: str | os.PathLike, obs_dim: int | None = None, act_dim: int | None = None
) -> TransitionData:
    """Loads and validates a D4RL-layout HDF5 file (D4RL, Minari `main_data.hdf5`, or ours).

    Args:
      path: the `.hdf5` file (a Minari dataset directory holding `data/main_data.hdf5` or
        `main_data.hdf5` also works).
      obs_dim: expected observation dimension, checked when given.
      act_dim: expected action dimension, checked when given.

    Returns:
      TransitionData with float32 arrays and bool flags.

    Raises:
      FileNotFoundError: no such file.
      DatasetMismatchError (an InvalidDatasetError): the file's size or SHA-256 differs
        from its card (`check_against_card`), checked before HDF5 opens it.
      InvalidDatasetError (a ValueError): a temporary or incomplete file, not HDF5 or not
        readable by HDF5, a missing key, mismatched lengths, NaN/inf, wrong dims or an
        empty dataset.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        for candidate in ("data/main_data.hdf5", "main_data.hdf5"):
            if os.path.isfile(os.path.join(path, candidate)):
                path = os.path.join(path, candidate)
                break
    if not os.path.isfile(path):
        raise FileNotFoundError(f"load_d4rl: dataset file {path!r} does not exist.")
    if _TMP_NAME.match(os.path.basename(path)):
        raise InvalidDatasetError(
            f"{path}: this is an unfinished temporary file of write_d4rl; expected the final "
            "file name (the write that made it was interrupted)."
        )
    check_against_card(path)  # Raises DatasetMismatchError; reads no HDF5.
    if not h5py.is_hdf5(path):
        raise InvalidDatasetError(f"{path}: not an HDF5 file; expected a D4RL-layout .hdf5 file.")
    try:
        arrays, meta = _read_file(path)
    except (OSError, RuntimeError, KeyError) as e:  # HDF5's errors on damaged files.
        raise InvalidDatasetError(
            f"{path}: HDF5 cannot read it ({type(e).__name__}: {e}); expected a complete "
            "D4RL-layout .hdf5 file (a truncated copy or an interrupted download reads so). "
            "Regenerate or download it again."
        ) from e
    fields = validate_arrays(path, obs_dim=obs_dim, act_dim=act_dim, **arrays)
    return TransitionData(**fields, metadata=meta)
