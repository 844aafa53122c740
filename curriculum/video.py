"""``curriculum eval --video``: one episode from CarRacing's ``rgb_array`` renderer, written as
MP4 or GIF by imageio (the file's extension picks the format)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tasks.path_following import FPS

if TYPE_CHECKING:
    from curriculum.evaluate import EvalTarget

FORMATS = {".mp4": "imageio-ffmpeg", ".gif": "pillow"}
"""Extensions ``--video`` writes, and the package each needs besides imageio."""


def _writer() -> Any:
    try:
        import imageio.v3 as iio
    except ImportError:
        raise ImportError('recording a video needs imageio: pip install -e ".[video]"') from None
    return iio


def record_video(
    target: EvalTarget,
    seed: int,
    path: str | Path,
    *,
    fps: float | None = None,
    seconds: float | None = None,
    scale: float = 1.0,
) -> dict[str, Any]:
    """Drive ``target``'s policy for one episode on track ``seed`` and write what the renderer
    draws to ``path`` (.mp4 or .gif).

    Args:
        fps: frames per second of the video (default: 50, the simulation's, for MP4; 25 for
            GIF). Simulation steps in between are driven but not drawn, so the video plays in
            real time.
        seconds: stop after this much simulated time (default: the whole episode).
        scale: frame size relative to the renderer's 600x400 pixels.

    Returns: {"path", "frames", "fps", "steps", "seconds"} of what was written.
    """
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise ValueError(f"--video {path}: give a file ending in {' or '.join(FORMATS)}")
    iio = _writer()
    gif = path.suffix.lower() == ".gif"
    fps = float(fps or (25 if gif else FPS))
    if not 0 < fps <= FPS:
        raise ValueError(f"video fps must be in (0, {FPS}], got {fps}")
    every = max(1, round(FPS / fps))  # simulation steps per frame
    max_steps = None if seconds is None else int(seconds * FPS)

    env = target.env_fn(render_mode="rgb_array")
    frames = []
    steps = 0
    try:
        if target.reset is not None:
            target.reset(1)
        obs, _ = env.reset(seed=int(seed))
        done = False
        while not done and (max_steps is None or steps < max_steps):
            action = np.asarray(target.policy(obs[None]))[0]
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            if steps % every == 0:
                frames.append(_scaled(env.render(), scale))
            steps += 1
    finally:
        env.close()
    fps_out = FPS / every
    try:
        if gif:  # pillow takes the frame duration in milliseconds; loop=0 repeats for ever
            iio.imwrite(path, np.stack(frames), duration=1000 / fps_out, loop=0)
        else:  # imageio-ffmpeg; 600x400 frames divide into 8-pixel blocks, so none is resized
            iio.imwrite(path, np.stack(frames), fps=fps_out, macro_block_size=8)
    except ImportError as e:
        raise ImportError(f'writing {path.suffix} needs {e}: pip install -e ".[video]"') from None
    return {
        "path": str(path),
        "frames": len(frames),
        "fps": fps_out,
        "steps": steps,
        "seconds": steps / FPS,
    }


def _scaled(frame: np.ndarray, scale: float) -> np.ndarray:
    """``frame`` (H, W, 3) uint8 resized by ``scale`` (PIL's antialiasing filter)."""
    if scale == 1.0:
        return frame
    from PIL import Image

    h, w = frame.shape[:2]
    size = (max(8, round(w * scale / 8) * 8), max(8, round(h * scale / 8) * 8))  # 8-px blocks
    return np.asarray(Image.fromarray(frame).resize(size, Image.Resampling.LANCZOS))
