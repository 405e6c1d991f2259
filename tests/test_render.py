"""Off-screen rendering of maze states, GIF writing, and the errors for missing backends."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")  # CPU machines: apt-get install libosmesa6

import imageio.v3 as iio
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from rdm_jax.envs import maze2d, render


@pytest.fixture(scope="module")
def env_and_states():
    env = maze2d.make_maze("maze2d-umaze")
    reset_to = jax.jit(maze2d.maze_reset_to)
    goal = jnp.array([1.0, 1.0])
    states = [
        reset_to(env.params, jnp.array(xy), jnp.zeros(2), goal).pipeline_state
        for xy in ([3.0, 1.0], [3.0, 3.0], [1.0, 3.0])
    ]
    return env, states, reset_to


@pytest.mark.requires_gl
def test_render_frames_shape_and_content(env_and_states):
    env, states, reset_to = env_and_states
    frames = render.render_frames(env, states, width=160, height=120)
    assert frames.shape == (3, 120, 160, 3) and frames.dtype == np.uint8
    assert frames.std() > 10  # walls, floor and ball, not a blank image
    # The ball moved between frames, so the images differ (and only in a small region).
    diff = np.any(frames[0] != frames[1], axis=-1).mean()
    assert 0 < diff < 0.2
    # A stacked pytree (as from lax.scan), with extra leading dims, gives the same frames.
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *states)
    np.testing.assert_array_equal(render.render_frames(env, stacked, 160, 120), frames)
    batched = jax.tree.map(lambda x: jnp.stack([x, x]), stacked)  # [2, 3, ...]
    assert render.render_frames(env, batched, 160, 120).shape == (6, 120, 160, 3)
    # A brax State works too (its pipeline_state is rendered).
    state = reset_to(env.params, jnp.array([3.0, 1.0]), jnp.zeros(2), jnp.ones(2))
    np.testing.assert_array_equal(render.render_frames(env, state, 160, 120)[0], frames[0])


@pytest.mark.requires_gl
def test_write_gif(env_and_states, tmp_path):
    env, states, _ = env_and_states
    frames = render.render_frames(env, states, width=64, height=48)
    path = render.write_video(frames, tmp_path / "maze.gif", fps=10)
    assert path.stat().st_size > 0
    back = iio.imread(path, index=None)
    assert back.shape[0] == 3 and back.shape[1:3] == (48, 64)


def test_video_format_errors(tmp_path, monkeypatch):
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match=r"\.avi"):
        render.write_video(frames, tmp_path / "x.avi")
    with pytest.raises(ValueError, match="uint8"):
        render.write_video(frames.astype(np.float32), tmp_path / "x.gif")
    monkeypatch.setattr(render, "_has_module", lambda name: False)
    with pytest.raises(RuntimeError, match=r"imageio\[ffmpeg\]"):
        render.write_video(frames, tmp_path / "x.mp4")


def test_missing_backend_gives_instructions(env_and_states, monkeypatch):
    env, states, _ = env_and_states

    def no_gl(*args, **kwargs):
        raise mujoco.FatalError("gladLoadGL error")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    with pytest.raises(RuntimeError, match=r"MUJOCO_GL=osmesa.*libosmesa6"):
        render.render_frames(env, states)


def test_renderer_is_closed_on_error(env_and_states, monkeypatch):
    env, states, _ = env_and_states
    closed = []

    class Broken:
        def __init__(self, *args, **kwargs):
            pass

        def update_scene(self, data, camera):
            raise RuntimeError("boom")

        def close(self):
            closed.append(True)

    monkeypatch.setattr(mujoco, "Renderer", Broken)
    with pytest.raises(RuntimeError, match="boom"):
        render.render_frames(env, states)
    assert closed == [True]


def test_missing_osmesa_is_a_visible_skip(monkeypatch):
    import conftest

    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setattr(conftest.ctypes.util, "find_library", lambda name: None)
    assert "apt-get install libosmesa6" in conftest._offscreen_gl_missing()
    monkeypatch.setattr(conftest.ctypes.util, "find_library", lambda name: "libOSMesa.so.8")
    assert conftest._offscreen_gl_missing() is None
    monkeypatch.setenv("MUJOCO_GL", "egl")  # another backend: not ours to judge
    monkeypatch.setattr(conftest.ctypes.util, "find_library", lambda name: None)
    assert conftest._offscreen_gl_missing() is None
