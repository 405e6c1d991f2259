r"""Generates (or reuses) an offline dataset in the cache and prints its card.

  python experiments/make_dataset.py --dataset=maze2d-umaze
  python experiments/make_dataset.py --dataset=maze2d-large --num_steps=100000 --seed=1
  python experiments/make_dataset.py --dataset=hopper-medium-expert \
      --policy_dir=rdm_jax/policies/hopper
  python experiments/make_dataset.py --dataset=maze2d-umaze --out=/tmp/umaze.hdf5

The file lands in `--cache_dir` (default $RDM_JAX_DATA or ~/.cache/rdm_jax/datasets) under
a name that encodes the request, or at `--out`; its card is written beside it
(`<file>.card.json`). All logic lives in `rdm_jax.data.cache` / `rdm_jax.data.generate`.
"""

from __future__ import annotations

import time

from absl import app, flags, logging

from rdm_jax import progress as progress_lib
from rdm_jax.data import cache, card, generate

_DATASET = flags.DEFINE_enum(
    "dataset", "maze2d-umaze", list(generate.DATASET_NAMES), "Dataset to generate."
)
_NUM_STEPS = flags.DEFINE_integer(
    "num_steps", None, "Transitions (default D4RL's size for the dataset)."
)
_SEED = flags.DEFINE_integer("seed", 0, "Root seed.")
_PHYSICS = flags.DEFINE_string(
    "physics",
    None,
    "Maze2D: mjx | native (default mjx). Locomotion: native (default, the only one).",
)
_CACHE_DIR = flags.DEFINE_string("cache_dir", None, "Cache root (default $RDM_JAX_DATA).")
_OUT = flags.DEFINE_string("out", None, "Explicit output .hdf5 path instead of the cache.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "Regenerate even if a valid file exists.")
_ACTION_NOISE = flags.DEFINE_float(
    "action_noise",
    None,
    "Maze2D / manipulation: σ of the Gaussian action noise (defaults: Maze2D 0.5, D4RL's; "
    "manipulation 0.3).",
)
_WAYPOINT_NOISE = flags.DEFINE_float(
    "waypoint_noise",
    None,
    "Manipulation: σ (m) of the per-episode grasp-point offset, per axis (default 0.008).",
)
_WAYPOINT_RULE = flags.DEFINE_enum(
    "waypoint_rule",
    None,
    ["d4rl", "cell"],
    "Maze2D: when the data controller moves to the next waypoint: d4rl (default; D4RL's "
    "waypoint_controller.py, within 0.1 of it) or cell (on entering the next cell, the "
    "rdm_jax v1 data).",
)
_POLICY_DIR = flags.DEFINE_string(
    "policy_dir", None, "Locomotion: directory of behavior policies (default rdm_jax/policies)."
)
_NUM_ENVS = flags.DEFINE_integer(
    "num_envs",
    None,
    "Locomotion: episodes rolled out in lockstep (the data does not depend on it).",
)


def _options() -> dict:
    options = {}
    if _ACTION_NOISE.value is not None:
        options["action_noise"] = _ACTION_NOISE.value
    if _WAYPOINT_NOISE.value is not None:
        options["waypoint_noise"] = _WAYPOINT_NOISE.value
    if _WAYPOINT_RULE.value is not None:
        options["waypoint_rule"] = _WAYPOINT_RULE.value
    if _POLICY_DIR.value is not None:
        options["policy_dir"] = _POLICY_DIR.value
    if _NUM_ENVS.value is not None:
        options["num_envs"] = _NUM_ENVS.value
    return options


def main(argv):
    del argv  # Unused.
    start = time.perf_counter()
    bar: list[progress_lib.Progress] = []

    def progress(done: int, total: int) -> None:
        if not bar:
            bar.append(progress_lib.Progress(_DATASET.value, total, "steps", t0=start))
        bar[0].update(done)

    result = cache.get_or_create(
        _DATASET.value,
        num_steps=_NUM_STEPS.value,
        seed=_SEED.value,
        physics=_PHYSICS.value,
        cache_dir=_CACHE_DIR.value,
        overwrite=_OVERWRITE.value,
        out=_OUT.value,
        progress=progress,
        **_options(),
    )
    if bar:
        bar[0].close()
    verb = "Generated" if result.created else "Reused"
    logging.info("%s %s in %.1f s", verb, result.path, time.perf_counter() - start)
    print(card.format_card(card.dataset_card(result.data, _DATASET.value)))
    print(f"file: {result.path}\ncard: {card.card_path(result.path)}")


if __name__ == "__main__":
    app.run(main)
