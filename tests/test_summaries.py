"""TensorBoard summaries: tags of a training log point, evaluation event files, the reader.

The training loop's summaries are tested with a real run in test_training.py, and the
scripts' event files end to end in test_experiments.py.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from rdm_jax import rollout, summaries, training

TC = training.TrainConfig(learning_rate=1e-3, ema_start=4, ema_decay=0.9)


def _f32(x):
    """The value TensorBoard stores (simple_value is a float32)."""
    return float(np.float32(x))


def test_train_scalars_golden():
    row = {"loss": 1.5, "diffusion_loss": 1.0, "inv_loss": 0.5, "grad_norm": 2.0, "step": 4}
    row["steps_per_s"] = 10.0
    got = summaries.train_scalars(4, row, TC, inverse_dynamics=True)
    assert got == {
        "train/loss": 1.5,
        "train/loss_diffusion": 1.0,
        "train/loss_inverse": 0.5,
        "train/grad_norm": 2.0,
        "train/steps_per_s": 10.0,
        "train/learning_rate": 1e-3,
        # Step 4 ran from state.step = 3 < ema_start = 4: decay 0 (the EMA copies params).
        "train/ema_decay": 0.0,
    }
    # Step 5 ran from state.step = 4 = ema_start: the configured decay. No inverse model:
    # its constant 0 loss is not written; an unknown metric keeps its name under train/.
    got = summaries.train_scalars(5, {"loss": 1.0, "inv_loss": 0.0, "x": 3.0}, TC, False)
    assert got == {
        "train/loss": 1.0,
        "train/x": 3.0,
        "train/learning_rate": 1e-3,
        "train/ema_decay": 0.9,
    }


def _log(kl, alive):
    """A numpy EpisodeLog [B, T] whose only meaningful fields are kl and alive."""
    zeros = np.zeros(np.shape(kl), np.float32)
    log = rollout.EpisodeLog(**{f: zeros for f in rollout.EpisodeLog._fields})
    return log._replace(kl=np.asarray(kl, np.float32), alive=np.asarray(alive, bool))


def test_eval_summaries_scalars_and_kl_histogram(tmp_path):
    nan = float("nan")
    # [B=2, T=3]: NaN where the KL was not computed; the last step of episode 1 is after
    # its end (alive False), so its 9.0 is not a value the rule saw.
    rdm = _log([[nan, 0.1, 0.3], [0.2, nan, 9.0]], [[1, 1, 1], [1, 1, 0]])
    dd = _log(np.full((2, 3), nan), np.ones((2, 3)))
    rows = [
        {"setting": "rdm-f0.1-s0.2", "normalized_score_mean": 80.0, "return_mean": 40.0},
        {"setting": "dd-s8-f2", "normalized_score_mean": nan, "return_mean": 30.5},
    ]
    for r, steps in zip(rows, (100.0, 60.0), strict=True):
        r.update(diffusion_steps_mean=steps, replans_future_mean=2.5, replans_scratch_mean=1.0)
    np.testing.assert_array_equal(summaries.finite_kl(rdm), np.float32([0.1, 0.3, 0.2]))
    results = str(tmp_path)
    summaries.write_eval_summaries(results, rows, {"rdm-f0.1-s0.2": rdm, "dd-s8-f2": dd})
    path = summaries.write_eval_summaries(results, rows, {"rdm-f0.1-s0.2": rdm, "dd-s8-f2": dd})
    logdir = os.path.join(results, summaries.TENSORBOARD_SUBDIR)
    assert os.listdir(logdir) == [os.path.basename(path)]  # the rewrite replaced the first
    got = summaries.read_summaries(logdir)
    assert got.scalars["eval/rdm-f0.1-s0.2/normalized_score"] == {0: 80.0}
    assert got.scalars["eval/dd-s8-f2/return"] == {0: 30.5}
    assert "eval/dd-s8-f2/normalized_score" not in got.scalars  # NaN: skipped
    for m in ("diffusion_steps", "replans_future", "replans_scratch"):
        assert got.scalars[f"eval/dd-s8-f2/{m}"] == {0: rows[1][f"{m}_mean"]}
    assert set(got.histograms) == {"eval/rdm-f0.1-s0.2/kl"}  # DD computed no KL
    h = got.histograms["eval/rdm-f0.1-s0.2/kl"][0]
    assert h.num == 3
    assert (h.min, h.max) == (_f32(0.1), _f32(0.3))
    np.testing.assert_allclose(h.sum, 0.6, rtol=1e-6)


def test_reader_applies_purge_step_and_checks_records(tmp_path):
    logdir = str(tmp_path)
    first = summaries.make_writer(logdir)
    for s in (1, 2, 3, 4):
        first.add_scalar("train/loss", float(s), s)
    first.close()
    # A run resumed from step 2's checkpoint: TensorBoard hides the first file's 3 and 4.
    second = summaries.make_writer(logdir, purge_step=3)
    second.add_scalar("train/loss", 30.0, 3)
    second.close()
    assert len(os.listdir(logdir)) == 2
    got = summaries.read_summaries(logdir)
    assert got.scalars == {"train/loss": {1: 1.0, 2: 2.0, 3: 30.0}}
    # A flipped payload byte fails the record's CRC, naming the file.
    (path,) = [os.path.join(logdir, p) for p in sorted(os.listdir(logdir))[:1]]
    with open(path, "r+b") as f:
        f.seek(20)
        byte = f.read(1)
        f.seek(20)
        f.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(ValueError, match="CRC"):
        summaries.read_summaries(logdir)
    with pytest.raises(FileNotFoundError, match="No event files"):
        summaries.read_summaries(str(tmp_path / "empty"))


def test_importing_the_package_and_scripts_does_not_import_tensorboardx():
    code = (
        "import sys, rdm_jax.summaries, experiments.train, experiments.sweep; "
        "assert 'tensorboardX' not in sys.modules, 'tensorboardX imported'"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
