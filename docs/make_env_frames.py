"""Render one frame per cai_envs environment into ``docs/_static/`` for docs/environments.md.

One function per environment, each returning the path it wrote; add yours to ``FRAME_MAKERS``. Run from the
repository root::

    python docs/make_env_frames.py                # every environment
    python docs/make_env_frames.py one_d_slide    # only some
"""

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np

STATIC_DIR = Path(__file__).resolve().parent / "_static"


def _save_png(frame: np.ndarray, path: Path) -> Path:
    """Write an (H, W, 3) uint8 frame as a PNG (matplotlib's Agg-backed image writer, no GUI)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image

    path.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(path, frame)
    return path


def make_one_d_slide_frame(out_dir: Path = STATIC_DIR) -> Path:
    """1D-Slide just after the agent has hit the object: the object slides towards the goal zone (red).

    :param out_dir: folder to write ``one_d_slide.png`` to.
    :return: the path written.
    """
    from cai_envs.one_d_slide import OneDSlideEnv

    env = OneDSlideEnv(render_mode="rgb_array", render_width=800, render_height=160)
    env.reset(seed=4)
    for _ in range(30):  # full throttle until the first contact, then one more step so that the gap shows
        _, _, _, _, info = env.step(np.array([1.0], dtype=np.float32))
        if info["is_contact"]:
            break
    env.step(np.array([0.0], dtype=np.float32))
    frame = env.render()
    assert frame is not None
    return _save_png(frame, out_dir / "one_d_slide.png")


#: name -> function writing that environment's frame(s).
FRAME_MAKERS: dict[str, Callable[[Path], Path]] = {
    "one_d_slide": make_one_d_slide_frame,
}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("names", nargs="*", help=f"environments to render, among {sorted(FRAME_MAKERS)} (default: all)")
    parser.add_argument("--out-dir", type=Path, default=STATIC_DIR)
    args = parser.parse_args(argv)
    unknown = sorted(set(args.names) - set(FRAME_MAKERS))
    if unknown:
        parser.error(f"unknown environments {unknown}; known: {sorted(FRAME_MAKERS)}")
    for name in args.names or list(FRAME_MAKERS):
        print(FRAME_MAKERS[name](args.out_dir))


if __name__ == "__main__":
    main()
