"""Off-screen rendering of MJX rollouts with native MuJoCo, and GIF/MP4 writing.

Only the env contract is used: `env.mj_model` (a mujoco.MjModel of the same model as
`env.sys`) and pipeline states that are `mjx.Data` (single, or stacked by `lax.scan` /
`vmap`). qpos, qvel and (if the model has mocap bodies, e.g. the maze goal marker)
mocap_pos are copied into an `MjData`, `mj_forward` fills the rest.

Headless machines need an off-screen GL backend chosen *before* `mujoco` is imported:
`MUJOCO_GL=egl` (GPU) or `MUJOCO_GL=osmesa` (CPU; Debian/Ubuntu: `apt-get install libosmesa6`).
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

_BACKEND_HELP = (
    "No MuJoCo rendering backend works here (MUJOCO_GL={gl!r}): {err}. On a headless "
    "machine set MUJOCO_GL=egl (GPU) or MUJOCO_GL=osmesa (CPU) before Python imports "
    "mujoco; for osmesa on Debian/Ubuntu: apt-get install libosmesa6."
)


def _as_frames(array, width: int) -> np.ndarray:
    """[..., width] (any leading dims, or none) -> [T, width] float64."""
    array = np.asarray(array, dtype=np.float64)
    return array.reshape(-1, width)


def _data(x):
    """An mjx.Data, or the pipeline_state of a brax State."""
    return getattr(x, "pipeline_state", x)


def _stack(pipeline_states):
    if isinstance(pipeline_states, Sequence):
        pipeline_states = [_data(d) for d in pipeline_states]
        if not pipeline_states:
            raise ValueError("pipeline_states is empty; expected at least one mjx.Data.")
        fields = ("qpos", "qvel", "mocap_pos")
        return {f: np.stack([np.asarray(getattr(d, f)) for d in pipeline_states]) for f in fields}
    pipeline_states = _data(pipeline_states)
    return {f: getattr(pipeline_states, f) for f in ("qpos", "qvel", "mocap_pos")}


def _make_renderer(mj_model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    try:
        return mujoco.Renderer(mj_model, height=height, width=width)
    except ValueError:
        raise  # Size larger than the model's offscreen buffer: mujoco's message is clear.
    except Exception as err:
        gl = os.environ.get("MUJOCO_GL", "<unset>")
        raise RuntimeError(_BACKEND_HELP.format(gl=gl, err=f"{type(err).__name__}: {err}")) from err


def render_frames(
    env,
    pipeline_states,
    width: int = 320,
    height: int = 240,
    camera: int | str | None = None,
) -> np.ndarray:
    """Renders pipeline states to RGB frames.

    Args:
      env: follows the env contract (has `mj_model`); wrappers pass it through.
      pipeline_states: one `mjx.Data`, a stacked one (leaves [T, ...] or [B, T, ...]; all
        leading dims are flattened in C order) or a list of them; brax States (single or
        stacked) are accepted too (their `pipeline_state` is used).
      width, height: pixels; at most the model's offscreen buffer (640 x 480 by default).
      camera: camera name or id; None = the model's first camera if it has one (maze: "top",
        the whole maze with rows downward), else MuJoCo's free camera.

    Returns:
      uint8 [T, height, width, 3].

    Raises:
      RuntimeError: no GL backend works (the message says how to get one).
    """
    mj_model = env.mj_model
    states = _stack(pipeline_states)
    qpos = _as_frames(states["qpos"], mj_model.nq)  # [T, nq]
    qvel = _as_frames(states["qvel"], mj_model.nv)  # [T, nv]
    if qpos.shape[0] != qvel.shape[0]:
        raise ValueError(f"qpos gives {qpos.shape[0]} frames but qvel {qvel.shape[0]}.")
    mocap = None
    if mj_model.nmocap:
        mocap = _as_frames(states["mocap_pos"], mj_model.nmocap * 3).reshape(-1, mj_model.nmocap, 3)
    if camera is None:
        camera = 0 if mj_model.ncam > 0 else -1
    data = mujoco.MjData(mj_model)
    frames = np.empty((qpos.shape[0], height, width, 3), np.uint8)
    renderer = _make_renderer(mj_model, height, width)
    try:
        for t in range(qpos.shape[0]):  # Host loop over frames (not jitted).
            data.qpos[:] = qpos[t]
            data.qvel[:] = qvel[t]
            if mocap is not None:
                data.mocap_pos[:] = mocap[t]
            mujoco.mj_forward(mj_model, data)
            renderer.update_scene(data, camera=camera)
            frames[t] = renderer.render()
    finally:
        renderer.close()
    return frames


def _has_module(name: str) -> bool:
    return importlib.util.find_spec(name) is not None


def write_video(frames: np.ndarray, path: str | os.PathLike, fps: float = 30.0) -> Path:
    """Writes uint8 frames [T, H, W, 3] to `path`; the extension picks the format.

    ".gif" uses imageio's pillow plugin (always available). ".mp4" needs imageio-ffmpeg or
    PyAV (`pip install imageio[ffmpeg]`).

    Returns:
      The path written.

    Raises:
      ValueError: bad frames, fps or extension. RuntimeError: no MP4 writer installed.
    """
    import imageio.v2 as imageio_v2
    import imageio.v3 as iio

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
        raise ValueError(f"frames has shape {frames.shape}; expected [T>=1, H, W, 3].")
    if frames.dtype != np.uint8:
        raise ValueError(f"frames has dtype {frames.dtype}; expected uint8.")
    if not fps > 0:
        raise ValueError(f"fps must be > 0; got {fps}.")
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".gif":
        # Pillow takes the frame duration in milliseconds (GIF stores 10 ms units).
        iio.imwrite(path, frames, extension=".gif", duration=1000.0 / fps, loop=0)
    elif ext == ".mp4":
        if _has_module("imageio_ffmpeg"):
            imageio_v2.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
        elif _has_module("av"):
            iio.imwrite(path, frames, plugin="pyav", fps=fps, codec="libx264")
        else:
            raise RuntimeError(
                f"Cannot write {str(path)!r}: no MP4 writer installed. "
                "Run `pip install imageio[ffmpeg]` (or `pip install av`), or use a .gif path."
            )
    else:
        raise ValueError(f"Unsupported video extension {ext!r} in {str(path)!r}; use .gif or .mp4.")
    return path
