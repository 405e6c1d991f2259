"""Pools the episodes of several evaluate folders into one table (mean ± SE over seeds).

Long tables run in pieces on the CPU (one seed, or one method, per `experiments.evaluate`
call), so a session that stops loses one piece, not the table. This reads each piece's
`episodes.json` and `meta.json`, checks that no (setting, seed, episode) appears twice and
that every piece has the same checkpoint, env and episode length, and writes `summary.json`,
`summary.csv`, `episodes.json` and `sources.json` (the pieces, as given) to `--out`, then
prints the table.

  python scripts/pool_tables.py --out=results/maze2d-large/eval/table20 \
      results/maze2d-large/eval/table20_s100 results/maze2d-large/eval/table20_s101 ...
"""

from __future__ import annotations

import dataclasses
import math
import os

from absl import app, flags

from rdm_jax import records, results_io
from rdm_jax import replan as rp
from rdm_jax import settings as settings_lib
from rdm_jax.enums import Method

_OUT = flags.DEFINE_string("out", None, "Folder of the pooled table.", required=True)
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Replace a pooled table in --out.")


_LIKELIHOOD_FIELDS = (
    "future_threshold",
    "scratch_threshold",
    "kl_steps",
    "kl_context",
    "escalate_within",
)


def _used(cfg: rp.ReplanConfig) -> rp.ReplanConfig:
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
    method reads, `_used`), not by label: two pieces may give one label to different
    settings (a label leaves out knobs such as `escalate_within`), and those are relabelled
    apart with `settings.setting_labels`.

    Raises:
      ValueError: no folders, a (setting, seed, episode) in two pieces, or pieces whose
        checkpoint, eval env or episode length differ.
    """
    if not folders:
        raise ValueError("No results folders given; expected one or more evaluate folders.")
    configs, where, pieces = [], None, []
    for folder in folders:
        res = results_io.load_results(folder)
        meta = res["meta"]
        here = (meta["checkpoint"], meta["env_name"], meta["episode_length"])
        if where is not None and here != where[0]:
            raise ValueError(
                f"{folder!r} holds {here} but {where[1]!r} holds {where[0]} (checkpoint, env, "
                "episode length); expected one of each."
            )
        where = where or (here, folder)
        index = {}
        for label, d in meta["settings"].items():
            cfg = _used(rp.ReplanConfig(**d))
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


def main(argv):
    folders = [os.path.normpath(f) for f in argv[1:]]
    out = _OUT.value
    summary_path = os.path.join(out, "summary.json")
    if os.path.exists(summary_path) and not _OVERWRITE.value:
        raise FileExistsError(f"{summary_path!r} exists; pass --overwrite to replace it.")
    episodes, rows = pool(folders)
    os.makedirs(out, exist_ok=True)
    results_io.write_json(os.path.join(out, "episodes.json"), episodes)
    results_io.write_json(summary_path, rows)
    results_io.write_csv(os.path.join(out, "summary.csv"), rows, list(rows[0]))
    results_io.write_json(os.path.join(out, "sources.json"), {"pieces": folders})
    print(results_io.format_table(rows))


if __name__ == "__main__":
    app.run(main)
