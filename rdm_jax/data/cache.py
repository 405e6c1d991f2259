"""A file cache of generated datasets, keyed by the full request.

`get_or_create(name, num_steps, seed, physics, **options)` returns the dataset of that
request: it loads `dataset_path(...)` if a valid file is there, and otherwise generates the
data (`rdm_jax.data.generate.generate_dataset`), writes it with `write_d4rl` (atomic: a
temporary file moved into place) and writes its card (`<file>.card.json`) beside it.

The key (`request`) is everything that determines the data: dataset name, steps, seed,
physics, the generator's data-affecting options, the generator's GENERATOR_VERSION and the
package version. Options that only change how the work is split (`chunk_size`) are not part
of it. The git commit is *not* part of the key (every commit would invalidate every file);
it is recorded in each file's metadata instead. A file is valid when it loads
(`load_d4rl` rejects temporary and incomplete files) and its metadata `request_hash` equals
the request's.

Directory: `$RDM_JAX_DATA`, default `~/.cache/rdm_jax/datasets`; one subdirectory per
dataset name.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from typing import Any, NamedTuple

from rdm_jax.data import card as card_lib
from rdm_jax.data import generate
from rdm_jax.data.d4rl import load_d4rl, write_d4rl
from rdm_jax.data.transitions import InvalidDatasetError, TransitionData

_LOG = logging.getLogger(__name__)

ENV_VAR = "RDM_JAX_DATA"
DEFAULT_DIR = os.path.join("~", ".cache", "rdm_jax", "datasets")
# Options that do not change the generated data (only how the work is chunked).
NON_DATA_OPTIONS = frozenset({"chunk_size"})


class CachedDataset(NamedTuple):
    """What `get_or_create` returns."""

    data: TransitionData
    path: str  # the .hdf5 file
    created: bool  # True if this call generated the data, False if it reused the file


def cache_dir() -> str:
    """`$RDM_JAX_DATA` if set and non-empty, else `~/.cache/rdm_jax/datasets` (expanded)."""
    return os.path.abspath(os.path.expanduser(os.environ.get(ENV_VAR) or DEFAULT_DIR))


def request(
    name: str,
    num_steps: int | None = None,
    seed: int = 0,
    physics: str | None = None,
    **options: Any,
) -> dict:
    """The canonical request: defaults filled in, versions added, non-data options dropped.

    Raises:
      ValueError: unknown dataset name, or an option value that is not JSON-serialisable.
    """
    generate.check_dataset_name(name)
    data_options = generate.data_options(name, options)
    req = {
        "dataset": name,
        "num_steps": generate.DEFAULT_STEPS[name] if num_steps is None else int(num_steps),
        "seed": int(seed),
        "physics": generate.default_physics(name) if physics is None else physics,
        "options": {k: v for k, v in sorted(data_options.items()) if k not in NON_DATA_OPTIONS},
        "generator_version": generate.generator_version(name),
        "rdm_jax_version": generate.code_version()["rdm_jax_version"],
    }
    try:
        json.dumps(req)
    except TypeError as e:
        raise ValueError(f"Dataset options {options!r} must be JSON-serialisable: {e}") from e
    return req


def request_hash(req: dict) -> str:
    """First 12 hex digits of the SHA-256 of the canonical JSON of `req`."""
    text = json.dumps(req, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def dataset_path(
    name: str,
    num_steps: int | None = None,
    seed: int = 0,
    physics: str | None = None,
    cache_dir: str | os.PathLike | None = None,
    **options: Any,
) -> str:
    """`<cache_dir>/<name>/<name>-n<steps>-s<seed>-<physics>-<hash>.hdf5` for a request."""
    req = request(name, num_steps, seed, physics, **options)
    root = _resolve_dir(cache_dir)
    stem = f"{name}-n{req['num_steps']}-s{req['seed']}-{req['physics']}-{request_hash(req)}"
    return os.path.join(root, name, stem + ".hdf5")


def _resolve_dir(directory: str | os.PathLike | None) -> str:
    if directory is None:
        return cache_dir()
    return os.path.abspath(os.path.expanduser(os.fspath(directory)))


def load_valid(path: str, req: dict) -> TransitionData | None:
    """The dataset at `path` if it loads and was made for `req`, else None (with a log line)."""
    if not os.path.isfile(path):
        return None
    try:
        data = load_d4rl(path)
    except InvalidDatasetError as e:
        _LOG.warning("Ignoring invalid cached dataset %s: %s", path, e)
        return None
    got = data.metadata.get("request_hash")
    if got != request_hash(req):
        _LOG.warning("Ignoring %s: request_hash %r, expected %r.", path, got, request_hash(req))
        return None
    return data


def save(path: str, data: TransitionData, req: dict) -> TransitionData:
    """Writes `data` (with the request in its metadata) and its card at `path`. -> the data."""
    metadata = {
        **data.metadata,
        "request_hash": request_hash(req),
        "request": json.dumps(req, sort_keys=True),
    }
    data = TransitionData(
        observations=data.observations,
        actions=data.actions,
        rewards=data.rewards,
        terminals=data.terminals,
        timeouts=data.timeouts,
        next_observations=data.next_observations,
        infos=data.infos,
        metadata=metadata,
    )
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_d4rl(path, data)
    card_lib.write_card(path, card_lib.dataset_card(data, req["dataset"]))
    return data


def get_or_create(
    name: str,
    num_steps: int | None = None,
    seed: int = 0,
    physics: str | None = None,
    cache_dir: str | os.PathLike | None = None,
    overwrite: bool = False,
    out: str | os.PathLike | None = None,
    progress: generate.ProgressFn | None = None,
    **options: Any,
) -> CachedDataset:
    """Loads the cached dataset of this request, or generates and caches it.

    Args:
      name, num_steps, seed, physics, **options: the request (see `generate_dataset`).
      cache_dir: the cache root (default `cache_dir()`).
      overwrite: regenerate even if a valid file exists.
      out: an explicit file path instead of the cache path (same validity rules).
      progress: progress(steps done, total) during generation.

    Returns:
      CachedDataset(data, path, created). A missing card is rewritten on reuse.
    """
    req = request(name, num_steps, seed, physics, **options)
    if out is not None:
        path = os.path.abspath(os.fspath(out))
    else:
        path = dataset_path(name, num_steps, seed, physics, cache_dir, **options)
    if not overwrite and (data := load_valid(path, req)) is not None:
        _LOG.info("Reusing %s", path)
        if not os.path.isfile(card_lib.card_path(path)):
            card_lib.write_card(path, card_lib.dataset_card(data, name))
        return CachedDataset(data, path, created=False)
    _LOG.info("Generating %s (%d steps) -> %s", name, req["num_steps"], path)
    data = generate.generate_dataset(
        name, req["num_steps"], seed, req["physics"], progress=progress, **options
    )
    data = save(path, data, req)
    return CachedDataset(data, path, created=True)
