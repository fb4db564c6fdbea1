"""Sparse success labels (SOLAR, paper 002 sec. 5.2 / app. E) from key presses (ROS-free).

A person (or the scripted judge) presses "solved", "failed" or "undo" while episodes run; the
``Labeler`` follows the sim's steps and turns presses into labels ``(stamp, label, episode)``:

- ``episode`` mode (SOLAR's rule): at an episode's end its last ``last_n`` frames are labelled
  1 if "solved" was pressed at any time during the episode (and not taken back), else 0. A
  "failed" press withdraws an earlier "solved" of the same episode; "undo" takes back the
  newest press of the episode.
- ``frame`` mode: every frame that arrives within ``window`` seconds after a press is labelled
  by that press (1 for "solved", 0 for "failed"; a held key repeats, so holding it labels
  every frame). Labels of a press are sent once its window has closed, so "undo" can still take
  the newest press back; a press whose labels were already sent can no longer be undone.

A press with no episode in progress (before the first step, or between an episode's end and the
next one's first step) is refused and counted.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field

MODES = ("episode", "frame")
SOLVED, FAILED, UNDO = "solved", "failed", "undo"
KEYS = {"s": SOLVED, " ": SOLVED, "f": FAILED, "u": UNDO}  # q quits the keyboard node


@dataclass(frozen=True)
class LabelConfig:
    mode: str = "episode"
    last_n: int = 5
    window: float = 0.5

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.last_n < 1:
            raise ValueError(f"last_n must be >= 1, got {self.last_n}")
        if not self.window > 0:
            raise ValueError(f"window must be > 0 s, got {self.window}")


@dataclass(frozen=True)
class Label:
    stamp_ns: int  # the labelled camera frame
    label: int  # 1 solved, 0 failed
    episode: int


@dataclass
class _Press:
    kind: str
    time: float  # seconds on the caller's clock
    frames: list[int] = field(default_factory=list)  # frame stamps it labels (frame mode)


class Labeler:
    """Follow steps and presses; ``pending`` labels are taken with ``take()``."""

    def __init__(self, config: LabelConfig) -> None:
        self.config = config
        self.counters: Counter[str] = Counter()
        self.episode: int | None = None  # the episode in progress (None: none)
        self.step = 0
        self._frames: deque[int] = deque(maxlen=config.last_n)  # newest frame stamps
        self._recent: deque[tuple[int, float]] = deque(maxlen=256)  # (stamp, time) this episode
        self._presses: list[_Press] = []  # presses of the episode in progress
        self._ready: list[Label] = []
        self.sent = 0
        self.last_event = ""

    # -- inputs -----------------------------------------------------------------------------
    def on_step(self, episode: int, step: int, stamp_ns: int, episode_end: bool, now: float):
        """A ``sim/step`` message: frame ``stamp_ns`` is step ``step`` of ``episode``."""
        if episode < 0 or step < 0:
            raise ValueError(f"episode and step must be >= 0, got {episode}, {step}")
        if episode == self.episode and step < self.step:
            raise ValueError(f"step {step} of episode {episode} after step {self.step}")
        self._close_windows(now)
        if self.episode is not None and episode != self.episode:
            self._end_episode(truncated=True)  # a new episode started without an end
        if self.episode is None:
            self.episode, self._presses = episode, []
            self._frames.clear()
            self._recent.clear()
        self.step = step
        self._frames.append(stamp_ns)
        self._recent.append((stamp_ns, now))
        if self.config.mode == "frame":
            for press in self._presses:
                if press.kind != UNDO and now - press.time <= self.config.window:
                    press.frames.append(stamp_ns)
        if episode_end:
            self._end_episode(truncated=False)

    def press(self, kind: str, now: float) -> str:
        """A key press (SOLVED, FAILED or UNDO); returns what it did, for the status line."""
        if kind not in (SOLVED, FAILED, UNDO):
            raise ValueError(f"unknown press {kind!r}")
        self._close_windows(now)
        if self.episode is None:
            self.counters["presses_without_episode"] += 1
            self.last_event = f"{kind}: no episode running, ignored"
            return self.last_event
        if kind == UNDO:
            open_presses = [p for p in self._presses if p.kind != UNDO]
            if not open_presses:
                self.counters["undo_nothing"] += 1
                self.last_event = "undo: nothing to take back"
                return self.last_event
            taken = open_presses[-1]
            self._presses.remove(taken)
            self.counters["undone"] += 1
            self.last_event = f"undo: took back '{taken.kind}'"
            return self.last_event
        press = _Press(kind, now)
        if self.config.mode == "frame":  # frames already seen inside the window (a press
            # timed by the sim clock can arrive after the frame it judged)
            press.frames = [t for t, seen in self._recent if 0 <= seen - now <= self.config.window]
        self._presses.append(press)
        self.counters[f"pressed_{kind}"] += 1
        self.last_event = f"{kind} (episode {self.episode}, step {self.step})"
        return self.last_event

    def flush(self, now: float) -> None:
        """Close the frame windows that have passed (call it now and then)."""
        self._close_windows(now)

    # -- outputs ----------------------------------------------------------------------------
    def take(self) -> list[Label]:
        labels, self._ready = self._ready, []
        self.sent += len(labels)
        return labels

    def status(self) -> str:
        episode = "-" if self.episode is None else str(self.episode)
        solved = self.config.mode == "episode" and self._solved()
        return (
            f"ep {episode} step {self.step} | sent {self.sent}"
            + (" | SOLVED" if solved else "")
            + f" | {self.last_event or 's solved, f failed, u undo, q quit'}"
        )

    # -- internals --------------------------------------------------------------------------
    def _solved(self) -> bool:
        kinds = [p.kind for p in self._presses if p.kind != UNDO]
        return bool(kinds) and kinds[-1] == SOLVED

    def _close_windows(self, now: float) -> None:
        if self.config.mode != "frame":
            return
        still_open = []
        for press in self._presses:
            if now - press.time > self.config.window:
                self._emit_press(press)
            else:
                still_open.append(press)
        self._presses = still_open

    def _emit_press(self, press: _Press) -> None:
        value = 1 if press.kind == SOLVED else 0
        for stamp in press.frames:
            self._ready.append(
                Label(stamp, value, self.episode if self.episode is not None else 0)
            )

    def _end_episode(self, truncated: bool) -> None:
        if self.config.mode == "episode":
            value = 1 if self._solved() else 0
            for stamp in self._frames:
                self._ready.append(Label(stamp, value, self.episode))
            self.counters["episodes_labelled"] += 1
        else:
            for press in self._presses:  # the episode's open windows close with it
                self._emit_press(press)
        if truncated:
            self.counters["episodes_without_end"] += 1
        self.episode, self._presses = None, []
        self._frames.clear()
        self._recent.clear()
