"""How well does the plan likelihood predict failures? ROC AUC per likelihood context.

  python scripts/kl_separation.py [--episodes=16 --episode_length=0 --ks=5,10,20]

Runs episodes of the shipped Maze2D U-Maze planner (any checkpoint and config work) with
a replanning method that does not look at the likelihood (default: open-loop Diffuser, so
plans of every age 1 … H−1), records at every step the KL L_t of the plan in use in both
likelihood contexts ("observed_prefix", "remaining"; `rdm_jax.calibration`), defines a
failure at each step (maze: a wall contact or a tracking error ‖s̄_t − s_t‖ above
--tracking_error, normalized units; locomotion: a fall, `done`) and reports, per context,
failure kind and window k, the ROC AUC of L_t as a predictor of "a failure within the next
k steps" — also for each context divided by the median KL of its plan-age bin
("<context>/age", medians from the same run). Also writes the KL quantiles per plan age
(for per-age thresholds). The defaults
are a small, fast run (4 episodes); the full measurement is e.g. --episodes=32.

The episodes, failures, AUCs and quantiles are `failure_prediction.run_separation`; this
script turns its flags into the library's objects and writes JSON to --out (default
results/<env>/kl_separation/<name>.json).
"""

from __future__ import annotations

import os

from absl import app, flags, logging
from ml_collections import config_flags

from experiments import from_config, quiet_logs
from rdm_jax import failure_prediction, results_io

ROOT = os.path.join(os.path.dirname(__file__), "..")
config_flags.DEFINE_config_file(
    "config", os.path.join(ROOT, "experiments", "configs", "maze2d.py"), "Experiment config."
)
flags.DEFINE_string(
    "checkpoint", os.path.join(ROOT, "rdm_jax", "checkpoints", "maze2d-umaze"), "Planner."
)
flags.DEFINE_string("method", "diffuser", "How the episodes replan (replan.METHODS).")
flags.DEFINE_integer("scratch_interval", 0, "Scratch interval of the episodes (dd/diffuser).")
flags.DEFINE_integer("future_interval", 0, "Future-context interval of the episodes (dd).")
flags.DEFINE_integer("seed", 300, "Episode seed (disjoint from eval 100-104, sweep 200-204).")
flags.DEFINE_integer("episodes", 4, "Episodes to run.")
flags.DEFINE_integer("episode_length", 0, "T (0: the env's D4RL length).")
flags.DEFINE_float("epsilon", -1.0, "Random-action probability (< 0: config.eval.epsilon).")
flags.DEFINE_list("ks", ["5", "10", "20"], "Windows k: a failure within the next k steps.")
flags.DEFINE_float(
    "tracking_error", -1.0, "Maze: ‖s̄_t − s_t‖ (normalized) above this fails (< 0: quantile)."
)
flags.DEFINE_float("tracking_quantile", 0.9, "Maze: else the threshold is this quantile.")
flags.DEFINE_float("wall_margin", 0.02, "Maze: a wall contact is within radius + margin.")
flags.DEFINE_list("age_edges", ["1", "2", "4", "8", "16", "32", "64", "128", "256"], "Ages.")
flags.DEFINE_string("name", "kl_separation", "Output file name (without .json).")
flags.DEFINE_string("out", "", "Output JSON path (default results/<env>/kl_separation/).")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    quiet_logs.quiet_library_logs()
    f = flags.FLAGS
    config = f.config
    config.eval.episode_length = f.episode_length
    if f.epsilon >= 0:
        config.eval.epsilon = f.epsilon
    loaded, eval_env = from_config.load_for_eval(config, f.checkpoint)
    episodes = from_config.replan_config(
        config, f.method, scratch_interval=f.scratch_interval, future_interval=f.future_interval
    )
    out = failure_prediction.run_separation(
        loaded,
        eval_env,
        episodes,
        f.seed,
        f.episodes,
        [int(k) for k in f.ks],
        [int(e) for e in f.age_edges],
        checkpoint=f.checkpoint,
        epsilon=config.eval.epsilon,
        tracking_error=f.tracking_error if f.tracking_error >= 0 else None,
        tracking_quantile=f.tracking_quantile,
        wall_margin=f.wall_margin,
    )
    name = eval_env.name
    path = f.out or os.path.join(ROOT, "results", name, "kl_separation", f"{f.name}.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    results_io.write_json(path, out)
    logging.info("KL separation written to %s (%.1f s).", path, out["wall_time_s"])
    print(failure_prediction.format_separation(out["separation"]))


if __name__ == "__main__":
    app.run(main)
