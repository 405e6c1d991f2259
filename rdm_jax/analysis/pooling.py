"""Pools the episodes of several evaluate folders into one table (mean ± SE over seeds).

Long tables run in pieces (one seed, or one method, per `experiments.evaluate` call), so a
run that stops loses one piece, not the table. `pool` reads each piece's `episodes.json` and
`meta.json`, checks that no (setting, seed, episode) appears twice and that every piece has
the same checkpoint (path and step: a retrained planner keeps its path), env, episode length,
epsilon and random pushes, and matches settings by their recorded `ReplanConfig`;
`paired_difference` gives per-episode paired differences of two settings; `write_pooled`
and `write_paired` write the pooled folder.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from rdm_jax import provenance, records, results_io
from rdm_jax import replan as rp
from rdm_jax import settings as settings_lib
from rdm_jax.enums import Method

_LIKELIHOOD_FIELDS = (
    "future_threshold",
    "scratch_threshold",
    "kl_steps",
    "kl_context",
    "escalate_within",
)


def used_fields(cfg: rp.ReplanConfig) -> rp.ReplanConfig:
    """`cfg` with the fields its method never reads set to their defaults.

    Evaluate calls set thresholds for every method, so a DD setting of one piece can carry
    RDM's thresholds and another's the defaults; they are the same DD setting.
    """
    unused = [] if cfg.uses_likelihood else list(_LIKELIHOOD_FIELDS)
    if cfg.method != Method.SDM:
        unused.append("distance_threshold")
    default = rp.ReplanConfig(method=cfg.method)
    return dataclasses.replace(cfg, **{f: getattr(default, f) for f in unused})


def pool(folders: list[str]) -> tuple[list[dict], list[dict]]:
    """(episode records, summary rows) of the pieces `folders`, pooled.

    Settings are matched by their recorded `ReplanConfig` (meta.json; the fields their
    method reads, `used_fields`), not by label: two pieces may give one label to different
    settings (a label leaves out knobs such as `escalate_within`), and those are relabelled
    apart with `settings.setting_labels`.

    Raises:
      ValueError: no folders, a (setting, seed, episode) in two pieces, or pieces whose
        checkpoint (path or step), eval env, episode length, epsilon or pushes differ.
    """
    if not folders:
        raise ValueError("No results folders given; expected one or more evaluate folders.")
    configs, where, pieces = [], None, []
    for folder in folders:
        res = results_io.load_results(folder)
        meta = res["meta"]
        here = (
            meta["checkpoint"],
            meta.get("checkpoint_step"),
            meta["env_name"],
            meta["episode_length"],
            meta.get("epsilon", 0.0),
            meta.get("push"),  # None without pushes (and in metas older than pushes)
        )
        if where is not None and here != where[0]:
            raise ValueError(
                f"{folder!r} holds {here} but {where[1]!r} holds {where[0]} (checkpoint, "
                "checkpoint step, env, episode length, epsilon, pushes); expected one of each."
            )
        where = where or (here, folder)
        index = {}
        for label, d in meta["settings"].items():
            cfg = used_fields(rp.ReplanConfig(**d))
            if cfg not in configs:
                configs.append(cfg)
            index[label] = configs.index(cfg)
        pieces.append((folder, res["episodes"], index))
    labels = settings_lib.setting_labels(configs)
    episodes, seen = [], {}
    for folder, recs, index in pieces:
        for rec in recs:
            label = labels[index[rec["setting"]]]
            key = (label, rec["seed"], rec["episode"])
            if key in seen:
                raise ValueError(
                    f"Episode {key} is in both {seen[key]!r} and {folder!r}; expected each "
                    "(setting, seed, episode) in one piece only."
                )
            seen[key] = folder
            # JSON holds NaN as null (e.g. the success rate of a maze episode); records
            # written before a summary metric existed get NaN for it.
            rec = {m: math.nan for m in records.SUMMARY_METRICS} | {
                k: math.nan if v is None else v for k, v in rec.items()
            }
            episodes.append({**rec, "setting": label})
    return episodes, records.summarize(episodes)


def paired_difference(episodes: list[dict], a: str, b: str, metric: str = "normalized_score"):
    """Per-episode `metric` of `a` minus `b` (each a method or a setting label), over the
    episodes both ran.

    Episodes are matched by (seed, episode). Differences are averaged per seed first, so
    the SE is over seeds, as in `records.summarize`.

    Returns:
      dict(a, b, setting_a, setting_b, metric, n_seeds, n_episodes, mean, se); se is NaN
      for one seed.

    Raises:
      ValueError: a method with no setting or with several, or no episode in common.
    """
    by = {}
    for m in (a, b):
        labels = sorted({r["setting"] for r in episodes if m in (r["method"], r["setting"])})
        if len(labels) != 1:
            raise ValueError(
                f"Method or setting {m!r} has settings {labels} in the pooled episodes; "
                "expected exactly one for a paired difference (name a setting label)."
            )
        by[m] = (
            labels[0],
            {(r["seed"], r["episode"]): r[metric] for r in episodes if r["setting"] == labels[0]},
        )
    common = sorted(set(by[a][1]) & set(by[b][1]))
    if not common:
        raise ValueError(f"Methods {a!r} and {b!r} share no (seed, episode); expected some.")
    seeds = sorted({s for s, _ in common})
    per_seed = [np.mean([by[a][1][k] - by[b][1][k] for k in common if k[0] == s]) for s in seeds]
    mean, se = records.mean_se(np.array(per_seed))
    return dict(
        a=a,
        b=b,
        setting_a=by[a][0],
        setting_b=by[b][0],
        metric=metric,
        n_seeds=len(seeds),
        n_episodes=len(common),
        mean=mean,
        se=se,
    )


def parse_pairs(specs: Sequence[str]) -> list[tuple[str, str]]:
    """("A", "B") per "A:B" entry of `specs` (e.g. "rdm:dd").

    Raises:
      ValueError: an entry that is not A:B with both sides non-empty.
    """
    pairs = []
    for spec in specs:
        a, sep, b = spec.partition(":")
        if not (a and sep and b):
            raise ValueError(f"--paired entry {spec!r} is not A:B; expected e.g. rdm:dd.")
        pairs.append((a, b))
    return pairs


def refuse_existing(out: str, overwrite: bool) -> None:
    """Raises FileExistsError if `out` holds a pooled table (summary.json) and not `overwrite`."""
    summary_path = os.path.join(out, "summary.json")
    if os.path.exists(summary_path) and not overwrite:
        raise FileExistsError(f"{summary_path!r} exists; pass --overwrite to replace it.")


def write_pooled(
    out: str,
    folders: Sequence[str],
    argv: Sequence[str] | None = None,
    overwrite: bool = False,
) -> tuple[list[dict], list[dict]]:
    """Pools `folders` and writes the pooled table to `out`.

    Writes `summary.json`, `summary.csv`, `episodes.json`, `sources.json` (the pieces, as
    given) and `meta.json` (`provenance.provenance(argv)`: the command, the git commit, the
    versions and the machine).

    Returns:
      (pooled episode records, summary rows).

    Raises:
      FileExistsError: `out` holds a summary.json and not `overwrite`.
      ValueError: as `pool`.
    """
    refuse_existing(out, overwrite)
    episodes, rows = pool(list(folders))
    os.makedirs(out, exist_ok=True)
    results_io.write_json(os.path.join(out, "episodes.json"), episodes)
    results_io.write_json(os.path.join(out, "summary.json"), rows)
    results_io.write_csv(os.path.join(out, "summary.csv"), rows, list(rows[0]))
    results_io.write_json(os.path.join(out, "sources.json"), {"pieces": list(folders)})
    results_io.write_json(os.path.join(out, "meta.json"), provenance.provenance(argv))
    return episodes, rows


def write_paired(out: str, paired: Sequence[dict[str, Any]]) -> None:
    """Writes `paired_difference` results to `out`/paired.json (nothing if there are none)."""
    if paired:
        results_io.write_json(os.path.join(out, "paired.json"), list(paired))


def format_paired(d: dict[str, Any]) -> str:
    """One line of a `paired_difference`: "paired A - B: mean ± se (seeds, episodes)"."""
    return (
        f"paired {d['a']} - {d['b']}: {d['mean']:+.1f} ± {d['se']:.1f} "
        f"({d['n_seeds']} seeds, {d['n_episodes']} episodes)"
    )
