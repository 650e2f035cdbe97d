"""Gymnasium id registered on import, and the rgb_array render mode."""

import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest

import fe3lite
from fe3lite.layout import STATE
from rl.gym_env import Fe3liteGymEnv

ROOT = Path(__file__).resolve().parents[1]


def test_import_fe3lite_registers_the_id_without_a_register_call():
    code = ("import gymnasium, fe3lite\n"
            "env = gymnasium.make('fe3lite/Pairwise-v0')\n"
            "obs, info = env.reset(seed=0)\n"
            "print(type(env.unwrapped).__name__, obs.shape)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "Fe3liteGymEnv (10,)"


def _blue_near(env, frame, x_m, y_m, radius_px=4, rgb=(0x1F, 0x62, 0xD9)):
    """Is there ownship blue (#1f62d9), or the colour rgb, within radius_px of the point (x_m, y_m)
    of the frame?"""
    px, py = env._renderer.ax.transData.transform((x_m * 1e-3, y_m * 1e-3))
    row, col = frame.shape[0] - py, px
    d = np.abs(frame.astype(int) - np.array(rgb)).sum(axis=2)
    rr, cc = np.nonzero(d < 40)
    return bool((np.hypot(rr - row, cc - col) <= radius_px).any())


def test_rgb_array_frames_show_the_ownship_where_the_simulator_has_it():
    env = Fe3liteGymEnv(render_mode="rgb_array", config=fe3lite.SimConfig())
    env.reset(seed=3)
    frames, positions = [], []
    for k in range(41):
        if k:
            _, _, term, trunc, _ = env.step(75)           # +30 deg: the ownship turns right
            if term or trunc:
                break
        frames.append(env.render())
        positions.append(env.sim.state[0, [STATE.index("own_x"), STATE.index("own_y")]].tolist())
    first = frames[0]
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    assert all(f.shape == first.shape for f in frames)
    assert not np.array_equal(frames[0], frames[-1])
    (x0, y0), (x1, y1) = positions[0], positions[-1]
    assert np.hypot(x1 - x0, y1 - y0) > 300.0                 # it moved by more than the dot's size
    assert _blue_near(env, frames[0], x0, y0) and _blue_near(env, frames[-1], x1, y1)
    assert not _blue_near(env, frames[0], x1, y1)             # nothing blue there before it flew there
    env.close()


def test_render_collection_wrapper_and_errors():
    from gymnasium.wrappers import RenderCollection

    env = RenderCollection(gymnasium.make("fe3lite/Pairwise-v0", render_mode="rgb_array"))
    env.reset(seed=0)
    for _ in range(3):
        env.step(60)
    frames = env.render()
    assert len(frames) == 4 and frames[0].shape == frames[-1].shape
    assert Fe3liteGymEnv().render() is None
    with pytest.raises(ValueError, match="render_mode='human' is invalid"):
        Fe3liteGymEnv(render_mode="human")
    with pytest.raises(RuntimeError, match="before reset"):
        Fe3liteGymEnv(render_mode="rgb_array").render()


def test_record_video_writes_a_file(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(Fe3liteGymEnv(render_mode="rgb_array"), str(tmp_path), episode_trigger=lambda e: True)
    env.reset(seed=0)
    for _ in range(5):
        env.step(60)
    env.close()
    assert list(tmp_path.glob("*.mp4"))


def _rgb(hex_colour):
    return tuple(int(hex_colour[k:k + 2], 16) for k in (1, 3, 5))


def test_rgb_array_frames_draw_every_intruder_and_mark_the_primary():
    from rl.gym_render import INTR, OTHER

    cfg = fe3lite.SimConfig(n_intruders=3)
    env = Fe3liteGymEnv(config=cfg, generator="multi", render_mode="rgb_array")
    env.reset(seed=2)
    checked = 0
    for k in range(12):
        if k:
            _, _, term, trunc, _ = env.step(45)
            if term or trunc:
                break
        frame = env.render()
        assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
        xs = env.sim.intruder_column("x")[0].tolist()
        ys = env.sim.intruder_column("y")[0].tolist()
        gone = env.sim.intruder_column("arrived")[0].tolist()
        primary = int(env.sim.primary[0])
        own = env.sim.state[0, [STATE.index("own_x"), STATE.index("own_y")]].tolist()
        pts = [own] + list(zip(xs, ys))
        for j, (x, y) in enumerate(zip(xs, ys)):
            alone = all(np.hypot(x - px, y - py) > 400.0 for i, (px, py) in enumerate(pts) if i != j + 1)
            if gone[j] or not alone or max(abs(x), abs(y)) > 4000.0:
                continue
            want, other = (INTR, OTHER) if j == primary else (OTHER, INTR)
            assert _blue_near(env, frame, x, y, rgb=_rgb(want)), (k, j, primary)
            assert not _blue_near(env, frame, x, y, radius_px=2, rgb=_rgb(other)), (k, j, primary)
            checked += 1
    assert checked >= 6                                     # the primary and the others, over several frames
    assert "of 3)" in env._renderer.ax.get_title()
    with pytest.raises(ValueError, match=r"intruders: expected \(3, \d+\) rows"):
        env._renderer.record(env.sim.state[0].numpy(), intruders=np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"primary=5 is invalid: must be an intruder index in 0\.\.2"):
        env._renderer.record(env.sim.state[0].numpy(), intruders=env.sim.intruders[0].numpy(), primary=5)
    env.close()
