"""A video of one logged manipulation episode, with its KL curve.

  python -m experiments.video --results=workdir/open-box/eval/eval --setting=rdm-... \\
      [--episode=0] [--out=PATH.gif]

Renders the episode's observations (qpos rebuilt by `manipulation.qpos_from_obs`) with
MuJoCo's off-screen renderer (`MUJOCO_GL=osmesa` on a CPU machine) and writes
`<results>/plots/video_<setting>_<episode>.gif` and `kl_<setting>_<episode>.png` (the KL
curve with the disturbance steps marked when the run had disturbances).
"""

from __future__ import annotations

import os
import types

os.environ.setdefault("MUJOCO_GL", "osmesa")

import numpy as np
from absl import app, flags, logging

from rdm_jax import envs, plotting, results_io
from rdm_jax.envs import manipulation, manipulation_disturbance, render


def define_flags() -> None:
    """The script's flags (defined only when run as a script)."""
    flags.DEFINE_string("results", None, "Folder written by evaluate.py or sweep.py.")
    flags.DEFINE_string("setting", None, "Setting label (a file name under <results>/logs/).")
    flags.DEFINE_integer("episode", 0, "Logged episode (row of the log).")
    flags.DEFINE_string("out", "", "Output .gif / .mp4 (default: under <results>/plots/).")
    flags.DEFINE_integer("fps", 25, "Frames per second (the env runs at 25 steps/s).")
    flags.mark_flags_as_required(["results", "setting"])


def disturbance_markers(kind: str) -> list[tuple[float, str]]:
    """(step, label) of the disturbances of `kind` (`manipulation_disturbance.DISTURBANCES`)."""
    labels = {"grasp": "grasp pulled", "nudge": "hinge nudged"}
    return [
        (step, labels[name]) for step, name in manipulation_disturbance.disturbance_events(kind)
    ]


def write_episode_media(
    results: str, setting: str, episode: int = 0, out: str = "", fps: int = 25
) -> tuple[str, str]:
    """Writes the video and the KL curve of one logged episode; returns their paths.

    Raises:
      ValueError: the results are not of a manipulation env, or `episode` was not logged.
    """
    meta = results_io.load_results(results)["meta"]
    name = envs.env_name_from_dataset(meta["env_name"])
    if name not in envs.MANIPULATION_ENVS:
        raise ValueError(f"{results!r} holds {name!r} results; expected {envs.MANIPULATION_ENVS}.")
    log, pairs = results_io.load_log(os.path.join(results, "logs", f"{setting}.npz"))
    if not 0 <= episode < len(pairs):
        raise ValueError(f"episode={episode} is outside the {len(pairs)} logged episodes.")
    alive = log.alive[episode]
    qpos = manipulation.qpos_from_obs(log.obs[episode][alive])  # [T, 6]
    states = types.SimpleNamespace(qpos=qpos, qvel=np.zeros_like(qpos), mocap_pos=None)
    frames = render.render_frames(envs.make(name), states)
    stem = f"{setting}_{episode}"
    out = out or os.path.join(results, "plots", f"video_{stem}.gif")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    video = str(render.write_video(frames, out, fps=fps))
    seed, ep = (int(v) for v in pairs[episode])
    cfg = meta["settings"].get(setting, {})
    kl = plotting.plot_kl_curve(
        os.path.join(results, "plots", f"kl_{stem}.png"),
        log.kl[episode],
        log.decision[episode],
        alive,
        future_threshold=cfg.get("future_threshold"),
        scratch_threshold=cfg.get("scratch_threshold"),
        title=f"{name} {setting}: seed {seed}, episode {ep}",
        markers=disturbance_markers(meta.get("disturbance", "none")),
    )
    return video, kl


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    f = flags.FLAGS
    for path in write_episode_media(f.results, f.setting, f.episode, f.out, f.fps):
        logging.info("Wrote %s", path)
        print(path, flush=True)


if __name__ == "__main__":
    define_flags()
    app.run(main)
