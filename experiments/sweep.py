"""A diffusion-budget sweep: methods × thresholds / intervals × seeds, for budget curves.

  python -m experiments.sweep --config=experiments/configs/maze2d.py \
      --workdir=workdir/maze2d-umaze [--name=sweep] [--overwrite]

`experiments/evaluate.py`'s program over another grid (`evaluate.sweep_grid`), with the
same flags. The grid is `config.sweep`: RDM / RPDM points as (future, scratch) quantile
pairs of the calibration KL (one calibration, `config.eval.calibration_*`, serves every
point; fresh plans or plans in use, `config.eval.calibration_source`), each RDM pair at
every N_f of `config.sweep.rdm_n_future` (empty: `config.replan.n_future`) and
periodic-scratch setting of `config.sweep.rdm_periodic_scratch` (the ablation; empty: the
config's) and `escalate_within` of `config.sweep.rdm_escalate_within` and `repair_gap` of
`config.sweep.rdm_repair_gap` (empty: the config's), DD (scratch, future) intervals,
Diffuser scratch intervals and SDM distance thresholds. Every point runs all seeds ×
episodes in batched calls; points of one method share one compiled runner (thresholds and
intervals are traced `ReplanKnobs`, so a method compiles once, not once per point;
`meta.json` timing shows compile_s = 0 for the points that reused it). Results go to
`<workdir>/sweep/<name>/` in the format of `evaluate.py` (with its tensorboard/ folder
unless `--tensorboard=False`; meta.json records the command, git commit, versions and
machine; a checkpoint without SHA256SUMS needs `--allow_unverified`); `plot.py` draws the
return-vs-diffusion-steps curves.
"""

from __future__ import annotations

from collections.abc import Sequence

import ml_collections
from absl import app

from experiments import evaluate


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
    """`evaluate.run` over `evaluate.sweep_grid`: calibrates once, runs every grid point.

    Returns:
      (EvalResult, summary rows, results folder `<workdir>/sweep/<name>`).
    """
    return evaluate.run(
        config,
        workdir,
        evaluate.sweep_grid,
        checkpoint,
        name,
        overwrite,
        tensorboard,
        argv=argv,
        allow_unverified=allow_unverified,
    )


if __name__ == "__main__":
    evaluate.define_flags(name="sweep", subdir="sweep")
    app.run(evaluate.main_of(evaluate.sweep_grid))
