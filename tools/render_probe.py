"""How faithfully each task's frames show slow motion (the velocity the encoders read).

One joint of each task is moved 0.02 rad a step (0.4 rad/s at 20 Hz) for 40 steps; each
frame is rendered at 64 px times a factor, area-averaged to the 32 px the encoders see, and
compared with a 512 px render averaged the same way:

- change spread: std / mean of the summed absolute change between consecutive frames (the
  motion is uniform, so a faithful render changes each frame by about the same amount);
- change error: the summed absolute difference between the frame changes and the reference's,
  as a share of the reference's summed change.

usage: python tools/render_probe.py [--factors 1 2 4 8]
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np

from sim_bridge.tasks import get_task

JOINTS = {"pendulum": 0, "cartpole": 1, "reacher": 1}  # the pole's hinge, the elbow


def sweep(task: str, size: int, steps: int = 40, rate: float = 0.02) -> np.ndarray:
    """32 px grey frames (steps x 32 x 32) of the joint's sweep rendered at ``size`` px."""
    spec = get_task(task)
    model = mujoco.MjModel.from_xml_string(spec.mjcf(spec.variant("standard"), size))
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, size, size)
    k = size // 32
    frames = []
    for step in range(steps):
        data.qpos[:] = 0.0
        data.qpos[JOINTS[task]] = 0.1 + rate * step
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera="front")
        grey = renderer.render().astype(np.float64).mean(-1)
        frames.append(grey.reshape(32, k, 32, k).mean(axis=(1, 3)))
    renderer.close()
    return np.array(frames)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--factors", type=int, nargs="+", default=[1, 2, 4])
    args = parser.parse_args()
    for task in JOINTS:
        reference = np.diff(sweep(task, 512), axis=0)
        for factor in args.factors:
            change = np.diff(sweep(task, 64 * factor), axis=0)
            sizes = np.abs(change).sum(axis=(1, 2))
            error = np.abs(change - reference).sum() / np.abs(reference).sum()
            print(
                f"{task:9s} rendered at {64 * factor:4d} px (factor {factor}; the task's "
                f"{get_task(task).supersample}): change spread {sizes.std() / sizes.mean():.2f}, "
                f"change error {error:.2f}"
            )


if __name__ == "__main__":
    main()
