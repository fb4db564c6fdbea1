"""Episodes run without ROS (the ROS-free env, e.g. `dlgpd improve`) written as the bag the live
graph would have recorded (no ROS): camera frames, ``sim/step``, ``joint_states`` and
``labeler/sparse_reward``, stamped on a sim clock of one frame per ``dt`` with one ``dt`` between
episodes (a reset takes one step, as in the sim node), so the dataset loader, ``dlgpd bag
info``, ``train``, ``train-reward`` and gp_dynamics' evidence swaps read it like a recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recording.bag import BagWriter, TopicSpec
from recording.types import typestore

TOPICS = (
    ("/camera/image_raw", "sensor_msgs/msg/Image"),
    ("/sim/step", "dlgpd_interfaces/msg/StepInfo"),
    ("/joint_states", "sensor_msgs/msg/JointState"),
    ("/labeler/sparse_reward", "dlgpd_interfaces/msg/SparseLabel"),
)


class OfflineBag:
    """Write episodes one by one; ``close()`` (or a ``with`` block) finishes the bag."""

    def __init__(
        self, path: str | Path, dt: float, task: str, joint_names: tuple[str, ...], source: str
    ) -> None:
        self.writer = BagWriter(path, [TopicSpec(name, kind) for name, kind in TOPICS])
        self.store = typestore()
        self.dt, self.task, self.joint_names, self.source = dt, task, joint_names, source
        self._frame = 1  # global frame counter: the sim clock in steps
        self.episodes = 0

    def __enter__(self) -> OfflineBag:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.writer.close()

    def _header(self, stamp_ns: int, frame_id: str):
        types = self.store.types
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        return types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
            frame_id=frame_id,
        )

    def _write(self, topic: str, kind: str, msg, stamp_ns: int) -> None:
        self.writer.write(topic, self.store.serialize_cdr(msg, kind), log_time=stamp_ns)

    def write_episode(
        self,
        episode: int,
        variant: str,
        frames: np.ndarray,
        positions: np.ndarray,
        velocities: np.ndarray,
        efforts: np.ndarray,
        rewards: np.ndarray,
        labels: list[tuple[int, int]] = (),
    ) -> None:
        """One episode of F frames (``F x H x W x 3`` uint8) showing joint ``positions`` /
        ``velocities`` (``F x J``), the ``efforts`` applied after frames 0 .. F-2 (``F-1 x
        K``) and their ``rewards`` (NaN: not published); ``labels``: (frame, 1 or 0)."""
        types = self.store.types
        f = len(frames)
        if not (len(positions) == len(velocities) == f and len(efforts) == len(rewards) == f - 1):
            raise ValueError(
                f"{f} frames need {f} joint states and {f - 1} efforts and rewards, got "
                f"{len(positions)}, {len(efforts)} and {len(rewards)}"
            )
        stamps = [round((self._frame + k) * self.dt * 1e9) for k in range(f)]
        for k in range(f):
            t = stamps[k]
            image = frames[k]
            self._write(
                "/camera/image_raw",
                "sensor_msgs/msg/Image",
                types["sensor_msgs/msg/Image"](
                    header=self._header(t, "camera"),
                    height=image.shape[0],
                    width=image.shape[1],
                    encoding="rgb8",
                    is_bigendian=0,
                    step=image.shape[1] * 3,
                    data=np.ascontiguousarray(image, dtype=np.uint8).reshape(-1),
                ),
                t,
            )
            self._write(
                "/joint_states",
                "sensor_msgs/msg/JointState",
                types["sensor_msgs/msg/JointState"](
                    header=self._header(t, "world"),
                    name=list(self.joint_names),
                    position=np.asarray(positions[k], dtype=np.float64).reshape(-1),
                    velocity=np.asarray(velocities[k], dtype=np.float64).reshape(-1),
                    effort=np.zeros(0, dtype=np.float64),
                ),
                t,
            )
            last = k == f - 1
            self._write(
                "/sim/step",
                "dlgpd_interfaces/msg/StepInfo",
                types["dlgpd_interfaces/msg/StepInfo"](
                    header=self._header(t, "world"),
                    episode=episode,
                    step=k,
                    effort=np.zeros(0) if last else np.asarray(efforts[k], dtype=np.float64),
                    reward=0.0 if last else float(rewards[k]),
                    episode_end=last,
                    truncated=False,
                    task=self.task,
                    variant=variant,
                    command_timeouts=0,
                ),
                t,
            )
        for k, value in labels:
            self._write(
                "/labeler/sparse_reward",
                "dlgpd_interfaces/msg/SparseLabel",
                types["dlgpd_interfaces/msg/SparseLabel"](
                    header=self._header(stamps[k], "camera"),
                    label=int(value),
                    source=self.source,
                    episode=episode,
                ),
                stamps[k] + 1,  # after the frame it labels
            )
        self._frame += f + 1  # a reset takes one dt of sim time
        self.episodes += 1
