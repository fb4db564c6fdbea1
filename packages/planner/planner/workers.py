"""A second core for the planner's rollouts: worker processes that score part of each batch of
candidates (no ROS).

CEM's cost is almost all ``FusedMean.rollout_returns`` over its candidates, one batch per
iteration. Python threads share the GIL between torch's operations (two threads scored 1.5-1.7
times the candidates of one, docs/NOTEBOOK.md), so the share is handed to processes instead:
each holds a copy of the snapshot it was sent (once per snapshot, pickled), gets its slice of
the candidates over a pipe, and sends their returns back while the planner scores the rest.

A worker that dies, answers late or fails is dropped (counted as ``workers_lost``, its reason
kept in ``problems``), and the planner scores its slice itself from then on: a lost worker
costs speed, never a plan. ``close`` stops them; a planner that dies leaves its workers an end of file, on
which they exit.
"""

from __future__ import annotations

import os
import pickle
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from multiprocessing.connection import Connection

import torch
from gp_dynamics.objective import make_mean_objective

# a slice is a fraction of a plan's budget; a worker this late is taken for stuck
ANSWER_TIMEOUT = 2.0
STARTUP_TIMEOUT = 60.0  # a new worker imports torch before it is ready: about 2 s here
# fewer candidates than this per worker are scored by the planner alone (cem_ilqr's final
# comparison of two plans): the pipe's round trip would cost more than it saves
MIN_SLICE = 16


def _send(conn: Connection, message: tuple) -> None:
    """Plain pickles over the pipe: multiprocessing's own would hand torch tensors over as
    shared-memory handles, which a process it did not start cannot open."""
    conn.send_bytes(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL))


def _receive(conn: Connection) -> tuple:
    return pickle.loads(conn.recv_bytes())


def _serve(conn) -> None:
    """A worker's loop: ``("snapshot", token, class, state)`` installs a snapshot,
    ``("score", token, start, actions, terminal_weight, coast_steps, value_along)`` answers
    ``("ok", returns)`` or ``("error", message)``; end of file or ``("stop",)`` ends it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the planner's Ctrl-C is the planner's
    torch.set_num_threads(1)
    import gp_dynamics.posterior  # noqa: F401 - the snapshots' class, before saying ready

    _send(conn, ("ready",))
    snapshots: dict[int, object] = {}
    while True:
        try:
            message = _receive(conn)
        except (EOFError, OSError):
            return
        kind = message[0]
        if kind == "stop":
            return
        try:
            if kind == "snapshot":
                _, token, cls, state = message
                fused = cls.__new__(cls)
                fused.__dict__.update(state)
                if len(snapshots) >= 4:  # a snapshot and its twin without the value, twice
                    snapshots.pop(next(iter(snapshots)))
                snapshots[token] = fused
                continue
            _, token, start, actions, terminal_weight, coast_steps, value_along = message
            with torch.no_grad():
                returns = snapshots[token].rollout_returns(
                    torch.from_numpy(start),
                    torch.from_numpy(actions),
                    terminal_weight,
                    coast_steps,
                    value_along,
                )
            _send(conn, ("ok", returns.numpy()))
        except Exception as error:  # noqa: BLE001 - reported to the planner, which drops us
            try:
                _send(conn, ("error", f"{type(error).__name__}: {error}"))
            except (OSError, ValueError):
                return


def _start_worker() -> tuple:
    """A worker as ``python -m planner.workers FD`` on one end of a socket pair (not
    multiprocessing's spawn, which would import the planner's main module again), with the
    planner's import path."""
    ours, theirs = socket.socketpair()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    process = subprocess.Popen(
        [sys.executable, "-m", "planner.workers", str(theirs.fileno())],
        pass_fds=(theirs.fileno(),),
        env=env,
        stdin=subprocess.DEVNULL,
    )
    theirs.close()
    return process, Connection(ours.detach())


class RolloutWorkers:
    """``processes`` worker processes that score ``share`` of each batch of candidates
    between them (the planner scores the rest at the same time).

    Args:
        processes: worker processes (>= 1; each wants a core of its own to be of use).
        share: the fraction of a batch the workers score, split evenly between them.
    """

    def __init__(self, processes: int = 1, share: float = 0.5) -> None:
        if processes < 1:
            raise ValueError(f"processes must be >= 1, got {processes}")
        if not 0 < share < 1:
            raise ValueError(f"share must be in (0, 1), got {share}")
        self.share = share
        self.counters: Counter[str] = Counter()
        self.problems: list[str] = []
        self._holds: dict[int, int] = {}  # worker index -> token of the snapshot it holds
        self._tokens: dict[int, tuple] = {}  # id(snapshot) -> (snapshot, token), newest few
        self._next_token = 0
        self._workers: list[tuple] = []
        for _ in range(processes):
            self._workers.append(_start_worker())
        for index in range(len(self._workers) - 1, -1, -1):
            conn = self._workers[index][1]
            try:
                ready = conn.poll(STARTUP_TIMEOUT) and _receive(conn) == ("ready",)
            except (OSError, EOFError):
                ready = False
            if not ready:
                self._drop(index, "did not start")

    @property
    def alive(self) -> int:
        return len(self._workers)

    def _token(self, fused) -> int:
        held = self._tokens.get(id(fused))
        if held is not None and held[0] is fused:
            return held[1]
        self._next_token += 1
        if len(self._tokens) >= 4:
            self._tokens.pop(next(iter(self._tokens)))
        self._tokens[id(fused)] = (fused, self._next_token)
        return self._next_token

    def _drop(self, index: int, reason: str) -> None:
        process, conn = self._workers.pop(index)
        self.counters["workers_lost"] += 1
        self.problems.append(reason)
        conn.close()
        if process.poll() is None:
            process.kill()
        process.wait()
        self._holds = {}  # indices moved: every survivor is sent its snapshot again

    def objective(
        self,
        fused,
        start: torch.Tensor,
        terminal_weight: float = 0.0,
        coast_steps: int = 0,
        value_along: float = 0.0,
    ) -> Callable[[torch.Tensor], torch.Tensor]:
        """``fused.rollout_returns`` over actions ``N x H x K`` from ``start`` with the
        workers scoring their share; the same returns as the planner alone, to float32
        rounding."""
        local = make_mean_objective(fused, start, terminal_weight, coast_steps, value_along)
        start = start.reshape(-1).to(fused.dtype)  # as the workers get it

        def objective(actions: torch.Tensor) -> torch.Tensor:
            n = actions.shape[0]
            given = int(n * self.share) if self._workers else 0
            if given < MIN_SLICE * len(self._workers):
                return local(actions)
            token = self._token(fused)
            cuts = torch.linspace(n - given, n, len(self._workers) + 1).round().long().tolist()
            sent, here = [], [(0, n - given)]  # slices out to workers, slices scored here
            for index in range(len(self._workers) - 1, -1, -1):  # drops move later indices
                conn = self._workers[index][1]
                chunk = actions[cuts[index] : cuts[index + 1]].contiguous()
                try:
                    if self._holds.get(index) != token:
                        state = {k: v for k, v in fused.__dict__.items() if k != "_without_value"}
                        _send(conn, ("snapshot", token, type(fused), state))
                        self._holds[index] = token
                    _send(
                        conn,
                        (
                            "score",
                            token,
                            start.numpy(),
                            chunk.numpy(),
                            terminal_weight,
                            coast_steps,
                            value_along,
                        ),
                    )
                    sent.append((conn, cuts[index], cuts[index + 1]))
                except (OSError, ValueError, EOFError) as error:
                    self._drop(index, f"send: {error}")
                    here.append((cuts[index], cuts[index + 1]))
            returns = torch.empty(n, dtype=fused.dtype)
            for lo, hi in here:
                returns[lo:hi] = local(actions[lo:hi])
            for conn, lo, hi in sent:
                answer = None
                try:
                    if conn.poll(ANSWER_TIMEOUT):
                        answer = _receive(conn)
                except (OSError, EOFError) as error:
                    answer = ("error", f"receive: {error}")
                if answer is None or answer[0] != "ok" or answer[1].shape != (hi - lo,):
                    index = next(i for i, w in enumerate(self._workers) if w[1] is conn)
                    why = "no answer in time" if answer is None else str(answer[1])[:200]
                    self._drop(index, why)
                    returns[lo:hi] = local(actions[lo:hi])
                else:
                    returns[lo:hi] = torch.from_numpy(answer[1])
                    self.counters["worker_batches"] += 1
            return returns

        return objective

    def close(self, timeout: float = 2.0) -> None:
        for _, conn in self._workers:
            try:
                _send(conn, ("stop",))
            except (OSError, ValueError):
                pass
        deadline = time.monotonic() + timeout
        for process, conn in self._workers:
            try:
                process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
            conn.close()
        self._workers = []

    def pids(self) -> list[int]:
        return [process.pid for process, _ in self._workers]

    def __del__(self) -> None:  # a planner dropped without close: leave no process behind
        if getattr(self, "_workers", None):
            self.close(timeout=0.5)


if __name__ == "__main__":
    _serve(Connection(int(sys.argv[1])))
