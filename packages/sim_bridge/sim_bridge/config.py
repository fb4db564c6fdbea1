"""Settings of the sim_bridge node, one frozen dataclass shared by the node and offline tools."""

from __future__ import annotations

from dataclasses import dataclass, fields

from sim_bridge.tasks import INITIAL_STATES, TASKS, get_task

MODES = ("lockstep", "realtime")


@dataclass(frozen=True)
class SimConfig:
    """sim_bridge parameters. Field metadata "doc" becomes the ROS parameter description."""

    mode: str = "lockstep"
    task: str = "pendulum"
    variant: str = "standard"
    image_size: int = 64
    episode_frames: int = 30
    max_episodes: int = 0
    initial_state: str = "random"
    seed: int = 0
    command_timeout: float = 1.0
    autostart: bool = True
    wait_for_subscribers: int = 0
    wait_for_recorder: bool = False
    start_timeout: float = 30.0
    realtime_factor: float = 1.0
    qos_depth: int = 1000
    recorder_lag_max: int = 0
    publish_reward: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        get_task(self.task).variant(self.variant)
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size must be in [16, 1024], got {self.image_size}")
        if self.episode_frames < 2:
            raise ValueError(f"episode_frames must be >= 2, got {self.episode_frames}")
        if self.max_episodes < 0:
            raise ValueError(f"max_episodes must be >= 0 (0 = unlimited), got {self.max_episodes}")
        if self.initial_state not in INITIAL_STATES:
            raise ValueError(
                f"initial_state must be one of {INITIAL_STATES}, got {self.initial_state!r}"
            )
        if not self.command_timeout > 0:
            raise ValueError(f"command_timeout must be > 0 s, got {self.command_timeout}")
        if self.wait_for_subscribers < 0:
            raise ValueError(f"wait_for_subscribers must be >= 0, got {self.wait_for_subscribers}")
        if not self.start_timeout > 0:
            raise ValueError(f"start_timeout must be > 0 s, got {self.start_timeout}")
        if self.qos_depth < 1:
            raise ValueError(f"qos_depth must be >= 1, got {self.qos_depth}")
        if self.recorder_lag_max < 0:
            raise ValueError(f"recorder_lag_max must be >= 0, got {self.recorder_lag_max}")
        if not self.realtime_factor > 0:
            raise ValueError(f"realtime_factor must be > 0, got {self.realtime_factor}")


DESCRIPTIONS: dict[str, str] = {
    "mode": "lockstep: wait for one command per frame; realtime: step at 1/dt wall-clock (ZOH)",
    "task": f"the task (sim_bridge.tasks), one of {sorted(TASKS)}",
    "variant": "the task's variant: "
    + "; ".join(f"{name}: {', '.join(sorted(t.variants))}" for name, t in sorted(TASKS.items())),
    "image_size": "square camera image size in pixels",
    "episode_frames": "frames per episode (30 frames = 28 usable transitions)",
    "max_episodes": "stop stepping after this many episodes (0 = run until shut down)",
    "initial_state": "random: exploration (pendulum U(-pi,pi) x U(-8,8)); swingup: the "
    "evaluation start (pendulum pi+-0.05, +-0.05); goal: near the solved state (goal images); "
    "each task documents its distributions",
    "seed": "seed of the initial-state sampler",
    "command_timeout": "lockstep: seconds without a command after which the frame is published "
    "again (counted as command_timeouts); lockstep never applies an effort it was not sent",
    "autostart": "start the first episode at once; false: stay idle until a ~/reset call",
    "wait_for_subscribers": "before the first frame, wait for this many image subscribers "
    "(and, in lockstep, one command publisher)",
    "wait_for_recorder": "before the first frame, wait until the recorder (the node publishing "
    "recorder/progress) reads every topic this sim publishes and each of these publishers has "
    "matched every reader it can see, so the bag holds the first frame's image, joint state, "
    "step and clock alike (a reader seen but not yet matched would miss it)",
    "start_timeout": "seconds to wait for the subscribers (and the recorder) before starting "
    "anyway (logged and counted)",
    "realtime_factor": "realtime: wall-clock speed-up (1.0 = 20 Hz for dt = 0.05)",
    "qos_depth": "history depth of the reliable publishers (a lagging subscriber loses nothing "
    "until it is this many messages behind)",
    "publish_reward": "put the task's dense reward into sim/step; false: NaN there, for runs "
    "that must learn from labels alone (SOLAR; joint_states still carries the ground truth, "
    "from which evaluation computes the true return)",
    "recorder_lag_max": "lockstep: hold the next frame while the recorder (recorder/progress) "
    "is more than this many frames behind, so a slow recorder loses nothing; keep it well "
    "below the queue depths (0 = do not wait for a recorder)",
}

assert set(DESCRIPTIONS) == {f.name for f in fields(SimConfig)}
