"""A diffusion-budget sweep: methods × thresholds / intervals × seeds, for budget curves.

  python -m experiments.sweep --config=experiments/configs/maze2d.py \
      --workdir=workdir/maze2d-umaze [--name=sweep] [--overwrite]

The grid is `config.sweep`: RDM / RPDM points as (future, scratch) quantile pairs of the
calibration KL (one calibration, `config.eval.calibration_*`, serves every point; fresh
plans or plans in use, `config.eval.calibration_source`), each RDM pair at every N_f of
`config.sweep.rdm_n_future` (empty: `config.replan.n_future`) and periodic-scratch setting
of `config.sweep.rdm_periodic_scratch` (the ablation; empty: the config's) and
`escalate_within` of `config.sweep.rdm_escalate_within` and `repair_gap` of
`config.sweep.rdm_repair_gap` (empty: the config's), DD
(scratch, future) intervals, Diffuser scratch intervals and SDM distance thresholds. Every
point runs all seeds × episodes in batched calls; points of one method share one compiled
runner (thresholds and intervals are traced `ReplanKnobs`, so a method compiles once, not
once per point; `meta.json` timing shows compile_s = 0 for the points that reused it).
Results go to `<workdir>/sweep/<name>/` in the format of `evaluate.py` (with its
tensorboard/ folder unless `--tensorboard=False`; meta.json records the command, git
commit, versions and machine; a checkpoint without SHA256SUMS needs `--allow_unverified`);
`plot.py` draws the return-vs-diffusion-steps curves.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import ml_collections
from absl import app, flags, logging

from experiments import evaluate, from_config
from rdm_jax import replan as rp
from rdm_jax import settings as settings_lib


def run_sweep(
    config: ml_collections.ConfigDict,
    workdir: str,
    checkpoint: str = "",
    name: str = "sweep",
    overwrite: bool = False,
    tensorboard: bool = True,
    argv: Sequence[str] | None = None,
    allow_unverified: bool = False,
):
    """Calibrates once, runs every grid point, writes and prints results.

    `tensorboard` also writes `<results>/tensorboard/` (`summaries.write_eval_summaries`).
    `argv` is the command recorded in meta.json (`sys.argv`-style; None: called from
    Python). `allow_unverified` loads a checkpoint without SHA256SUMS.

    Returns:
      (EvalResult, summary rows, results folder).
    """
    s, e = config.sweep, config.eval
    out_dir = from_config.results_dir(workdir, from_config.SWEEP_SUBDIR, name)
    from_config.refuse_existing_results(out_dir, overwrite)
    seeds = tuple(s.seeds) or tuple(e.seeds)
    # Per-method bases: config.replan with config.methods[m]; the grid sets the swept fields.
    bases = {m: from_config.replan_config(config, m) for m in rp.METHODS}
    loaded, eval_env = from_config.load_for_eval(config, checkpoint or workdir, allow_unverified)
    cal = None
    rdm, rpdm = (), ()
    if s.rdm_quantiles or s.rpdm_quantiles:
        cal = from_config.calibrate(config, loaded, eval_env, seeds)
        rdm = settings_lib.thresholds_for_quantiles(cal.kl, s.rdm_quantiles, e.scratch_margin)
        rpdm = settings_lib.thresholds_for_quantiles(cal.kl, s.rpdm_quantiles, e.scratch_margin)
    settings = settings_lib.sweep_settings(
        bases,
        rdm_thresholds=rdm,
        rpdm_thresholds=rpdm,
        dd_intervals=tuple(tuple(p) for p in s.dd_intervals),
        diffuser_intervals=tuple(s.diffuser_intervals),
        sdm_thresholds=tuple(s.sdm_thresholds),
        rdm_n_future=tuple(s.get("rdm_n_future", ())),
        rdm_periodic_scratch=tuple(s.get("rdm_periodic_scratch", ())),
        rdm_escalate_within=tuple(s.get("rdm_escalate_within", ())),
        rdm_repair_gap=tuple(s.get("rdm_repair_gap", ())),
    )
    logging.info(
        "Sweep of %d settings × %d seeds × %d episodes.",
        len(settings),
        len(seeds),
        s.episodes_per_seed,
    )
    return evaluate.write_evaluation(
        config,
        checkpoint or workdir,
        loaded,
        eval_env,
        settings,
        seeds,
        s.episodes_per_seed,
        cal,
        out_dir,
        log_plans=s.log_plans,
        extra_meta={"episodes_per_seed": s.episodes_per_seed},
        overwrite=overwrite,
        tensorboard=tensorboard,
        argv=argv,
    )


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    from_config.quiet_library_logs()
    f = flags.FLAGS
    run_sweep(
        f.config,
        f.workdir,
        f.checkpoint,
        f.name,
        f.overwrite,
        f.tensorboard,
        argv=sys.argv,
        allow_unverified=f.allow_unverified,
    )


if __name__ == "__main__":
    evaluate.define_flags(name="sweep", subdir="sweep")
    app.run(main)
