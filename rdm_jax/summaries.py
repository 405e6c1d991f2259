"""TensorBoard summaries (tensorboardX event files) of training runs and evaluations.

| writer | folder | contents |
| --- | --- | --- |
| train.py | `<workdir>/tensorboard/` | `train/*` scalars at every log point |
| evaluate.py, sweep.py | `<results>/tensorboard/` | `eval/<setting>/*` scalars, KL histogram |

View them with `tensorboard --logdir=<workdir>` (tensorboard itself is a separate
`pip install tensorboard`). tensorboardX is imported only when a writer is made, so
`import rdm_jax` does not need it. `read_summaries` reads event files back without
TensorFlow or TensorBoard (TFRecord framing + tensorboardX's protobufs).
"""

from __future__ import annotations

import glob
import math
import os
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from rdm_jax import rollout, training

TENSORBOARD_SUBDIR = "tensorboard"
_EVENTS_GLOB = "events.out.tfevents.*"

# History keys of `training.run_training` -> TensorBoard tags; other keys become train/<key>.
TRAIN_TAGS = {
    "loss": "train/loss",
    "diffusion_loss": "train/loss_diffusion",
    "inv_loss": "train/loss_inverse",
    "grad_norm": "train/grad_norm",
    "steps_per_s": "train/steps_per_s",
}
# Summary-row means (`records.summarize`) written per setting as eval/<setting>/<metric>.
EVAL_METRICS = (
    "normalized_score",
    "return",
    "diffusion_steps",
    "replans_future",
    "replans_scratch",
)


def make_writer(logdir: str, purge_step: int | None = None):
    """A `tensorboardX.SummaryWriter` writing a new event file to `logdir` (created).

    Args:
      logdir: the folder of the event files.
      purge_step: TensorBoard hides events of earlier files in `logdir` at steps >= this
        (a resumed run replaces what a crashed one logged past its last checkpoint).

    Raises:
      ImportError: tensorboardX is not installed.
    """
    try:
        from tensorboardX import SummaryWriter
    except ImportError as e:
        raise ImportError(
            "TensorBoard summaries need tensorboardX (`pip install tensorboardX`); "
            "or pass --tensorboard=False."
        ) from e
    # The file name holds the time in seconds; the suffix keeps two writers of one second
    # apart (the second would truncate the first) and in the order they were made.
    suffix = f".{time.time_ns()}"
    return SummaryWriter(logdir, purge_step=purge_step, flush_secs=5, filename_suffix=suffix)


def train_scalars(
    step: int, metrics: Mapping[str, float], config: training.TrainConfig, inverse_dynamics: bool
) -> dict[str, float]:
    """TensorBoard tag -> value of one `run_training` log point.

    Args:
      step: steps done at the log point.
      metrics: the history row (loss parts, grad_norm, steps_per_s; "step" is skipped).
      config: the run's TrainConfig: the learning rate (constant: `make_optimizer` has no
        schedule) and the EMA decay of the last step (`train_step_fn`'s rule: 0 before
        `ema_start`, so the EMA copies the parameters).
      inverse_dynamics: the model has an inverse-dynamics loss (else its 0 is not written).
    """
    out = {TRAIN_TAGS.get(k, f"train/{k}"): float(v) for k, v in metrics.items() if k != "step"}
    if not inverse_dynamics:
        out.pop(TRAIN_TAGS["inv_loss"], None)
    out["train/learning_rate"] = float(config.learning_rate)
    out["train/ema_decay"] = float(config.ema_decay) if step - 1 >= config.ema_start else 0.0
    return out


def make_train_summary_fn(
    writer, config: training.TrainConfig, inverse_dynamics: bool
) -> Callable[[int, dict[str, float]], None]:
    """`summary_fn(step, metrics)` for `run_training`: writes `train_scalars` and flushes."""

    def summary_fn(step: int, metrics: dict[str, float]) -> None:
        for tag, value in train_scalars(step, metrics, config, inverse_dynamics).items():
            writer.add_scalar(tag, value, step)
        writer.flush()

    return summary_fn


def finite_kl(log: rollout.EpisodeLog) -> np.ndarray:
    """[n] the KL values the replanning rule saw: steps taken with a finite `log.kl` [B, T]."""
    kl = np.asarray(log.kl, np.float64)
    return kl[np.asarray(log.alive, bool) & np.isfinite(kl)]


def write_eval_summaries(
    results_dir: str, rows: Sequence[dict[str, Any]], logs: Mapping[str, rollout.EpisodeLog]
) -> str:
    """Writes an evaluation's event file to `<results_dir>/tensorboard/`, replacing old ones.

    Per setting (step 0): the scalars eval/<setting>/<m> for `EVAL_METRICS`, each the
    summary row's `<m>_mean` (mean over seeds of per-seed episode means; non-finite values,
    e.g. the normalized score of an env without D4RL references, are skipped), and the
    histogram eval/<setting>/kl of `finite_kl(logs[setting])` when it is not empty.

    Args:
      results_dir: the results folder (`results_io.write_results`); its tensorboard/ event
        files belong to its results, so they are replaced as `--overwrite` replaces those.
      rows: summary rows of `records.summarize`.
      logs: setting label -> numpy EpisodeLog [S*E, T, ...] (`EvalResult.logs`).

    Returns:
      The event file's path.
    """
    logdir = os.path.join(results_dir, TENSORBOARD_SUBDIR)
    for old in glob.glob(os.path.join(logdir, _EVENTS_GLOB)):
        os.remove(old)
    writer = make_writer(logdir)
    try:
        for row in rows:
            label = row["setting"]
            for m in EVAL_METRICS:
                value = row.get(f"{m}_mean")
                if value is not None and math.isfinite(value):
                    writer.add_scalar(f"eval/{label}/{m}", float(value), 0)
            kl = finite_kl(logs[label]) if label in logs else np.zeros((0,))
            if kl.size:
                writer.add_histogram(f"eval/{label}/kl", kl, 0)
    finally:
        writer.close()
    (path,) = glob.glob(os.path.join(logdir, _EVENTS_GLOB))
    return path


class Summaries(NamedTuple):
    """What `read_summaries` found.

    Attributes:
      scalars: tag -> {step: value}.
      histograms: tag -> {step: `HistogramProto` (min, max, num, sum, bucket_limit, bucket)}.
    """

    scalars: dict[str, dict[int, float]]
    histograms: dict[str, dict[int, Any]]


def _records(path: str):
    """The TFRecord payloads of one event file (length, masked CRCs checked)."""
    from tensorboardX.record_writer import masked_crc32c

    with open(path, "rb") as f:
        data = f.read()
    pos = 0
    while pos < len(data):
        if len(data) - pos < 12:
            raise ValueError(f"{path!r}: truncated record header at byte {pos}.")
        header = data[pos : pos + 8]
        (length,) = struct.unpack("<Q", header)
        (header_crc,) = struct.unpack("<I", data[pos + 8 : pos + 12])
        payload = data[pos + 12 : pos + 12 + length]
        end = pos + 12 + length + 4
        if header_crc != masked_crc32c(header) or end > len(data):
            raise ValueError(f"{path!r}: bad record header at byte {pos}; expected a TFRecord.")
        (payload_crc,) = struct.unpack("<I", data[end - 4 : end])
        if payload_crc != masked_crc32c(payload):
            raise ValueError(f"{path!r}: bad payload CRC of the record at byte {pos}.")
        yield payload
        pos = end


def read_summaries(logdir: str) -> Summaries:
    """Scalars and histograms of the event files in `logdir`, as TensorBoard would show them.

    Files are read in name order (= creation order); a later value at a step replaces an
    earlier one, and a file's `purge_step` (a SessionLog START) drops the earlier files'
    values at steps >= it.

    Raises:
      FileNotFoundError: `logdir` holds no event files.
    """
    from tensorboardX.proto import event_pb2

    paths = sorted(glob.glob(os.path.join(logdir, _EVENTS_GLOB)))
    if not paths:
        raise FileNotFoundError(
            f"No event files ({_EVENTS_GLOB}) in {logdir!r}; expected a folder written by "
            "rdm_jax.summaries."
        )
    out = Summaries(scalars={}, histograms={})
    for path in paths:
        for payload in _records(path):
            event = event_pb2.Event.FromString(payload)
            if event.session_log.status == event_pb2.SessionLog.START:
                for series in (*out.scalars.values(), *out.histograms.values()):
                    for s in [s for s in series if s >= event.step]:
                        del series[s]
            for v in event.summary.value:
                if v.HasField("histo"):
                    out.histograms.setdefault(v.tag, {})[event.step] = v.histo
                elif v.HasField("simple_value"):
                    out.scalars.setdefault(v.tag, {})[event.step] = v.simple_value
    return out
