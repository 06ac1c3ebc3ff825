"""A forked worker process that steps, stacks and encodes a group of envs (``pipeline="overlapped"``).

On 2 cores the loop is sequential: the next frames need the actions that this step's features give. What
can run side by side is *two groups of envs*: :class:`~offenc_bench.rl.vecenv.EncodedVecEnv` keeps the
first envs in its own process and hands the others to one worker, which steps them, stacks their frames
and runs the frozen encoder and ``head.reduce`` on them, while the main process does the same for its own
group. Each process runs torch with ``threads`` threads (default 1): two processes with 2 threads each on
2 cores slow each other badly (measured: docs/benchmarks.md), and at the CPU suites' sizes one thread per process loses
little on the encoder.

The worker is *forked* from the adapter after the first reset, so it inherits the envs (their state and
random generators), the encoder's weights and the head exactly as they are: no env is built twice and
nothing needs to be picklable. Every per-env step does what the sequential path does, in the same order,
so for a fixed seed the episodes are the same; the one condition is that the encoder's output for a clip
does not depend on how many other clips share its batch (true for torch's oneDNN convolutions at batch
>= 2; batch 1 uses another kernel, so each group holds at least 2 envs). ``tests/test_vecenv.py`` checks
old and new give the same episodes.

Messages (a duplex pipe): ``("step", actions)`` -> ``("ok", features, rewards, terminated, truncated,
infos, raw_rewards, starts)`` with each env's ``info`` of the step (before any auto-reset) and the generator
state each auto-reset began from; ``("stack",)`` -> ``("ok", stack)``; ``("close",)`` -> ``("closed",)``;
an exception in the worker comes back as ``("error", summary, traceback)`` and is raised in the main
process as :class:`EnvWorkerError`.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import traceback
import weakref
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

#: Seconds :meth:`EnvWorker.close` waits for the worker to finish before it terminates it.
CLOSE_TIMEOUT_S = 10.0


class EnvWorkerError(RuntimeError):
    """An exception in the env worker process (its traceback is in the message), or the worker died."""


class EnvWorkerDied(EnvWorkerError):
    """The env worker process is gone (killed, e.g. by the system's out-of-memory killer, or crashed)."""


def fork_available() -> bool:
    """Whether this platform can fork (the overlapped pipeline needs it)."""
    return "fork" in mp.get_all_start_methods()


class EnvWorker:
    """One forked process owning ``envs`` (already reset) and their frame stack ``stack``.

    Args:
        envs: the group's envs; the main process must not use its copies of them afterwards.
        stack: the group's current clips ``(n, 3, 4, H, W)`` uint8.
        step_group: ``step_group(envs, stack, actions) -> (stack, features, *outcome)``, the adapter's own
            per-group step (run in the worker); ``outcome`` (rewards, terminated, truncated, infos, raw
            rewards, starts) goes back as it is.
        threads: torch threads in the worker.
    """

    def __init__(
        self,
        envs: Sequence[Any],
        stack: torch.Tensor,
        step_group: Callable[..., tuple],
        threads: int = 1,
    ) -> None:
        if not fork_available():
            raise RuntimeError("the overlapped pipeline needs the 'fork' start method; use pipeline='sequential'")
        ctx = mp.get_context("fork")
        self._conn, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(
            target=_serve, args=(child, list(envs), stack, step_group, threads), daemon=True,
            name="offenc-bench-env-worker",
        )
        self.process.start()
        child.close()  # so a dead worker shows up as EOF here
        self._pending = False
        self._closed = False
        self._finalizer = weakref.finalize(self, _kill, self.process)

    def send_step(self, actions: np.ndarray) -> None:
        """Start one step of the group's envs with ``actions`` ``(n, A)``; :meth:`receive` gets the result."""
        if self._closed:
            raise EnvWorkerError("the env worker is closed")
        if self._pending:
            raise EnvWorkerError("the env worker's previous step failed or was not received; close the env")
        self._send(("step", actions))
        self._pending = True

    def receive(self) -> tuple[Any, ...]:
        """``(features, *outcome)`` of the step :meth:`send_step` began (see ``step_group``)."""
        reply = self._recv()
        if reply[0] == "error":
            raise EnvWorkerError(f"env worker failed: {reply[1]}\n--- worker traceback ---\n{reply[2]}")
        self._pending = False
        return reply[1:]

    def stack(self) -> np.ndarray:
        """The group's current clips (``(n, 3, 4, H, W)`` uint8), between steps (a resume state's digest)."""
        if self._pending:
            raise EnvWorkerError("the env worker is between send_step and receive")
        self._send(("stack",))
        return self.receive()[0]

    def close(self) -> None:
        """Close the group's envs in the worker and end it (terminated if it does not finish in time)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.process.is_alive():
                if self._pending and self._conn.poll(CLOSE_TIMEOUT_S):
                    self._conn.recv()  # the reply to a step nobody received
                self._conn.send(("close",))
                if self._conn.poll(CLOSE_TIMEOUT_S):
                    self._conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            pass
        finally:
            self.process.join(CLOSE_TIMEOUT_S)
            _kill(self.process)
            self._conn.close()
            self._finalizer.detach()

    def _send(self, message: tuple) -> None:
        try:
            self._conn.send(message)
        except (BrokenPipeError, OSError) as error:
            self.process.join(1.0)
            raise EnvWorkerDied(died(self.process)) from error

    def _recv(self) -> tuple:
        try:
            return self._conn.recv()
        except (EOFError, OSError) as error:
            self.process.join(1.0)
            raise EnvWorkerDied(died(self.process)) from error


def died(process: mp.process.BaseProcess) -> str:
    """Why the worker ``process`` is gone, in words: the signal that killed it (SIGKILL is what the system's
    out-of-memory killer sends) or its exit code."""
    code = process.exitcode
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        why = " (the system's out-of-memory killer sends it when memory runs out)" if -code == signal.SIGKILL else ""
        return f"the env worker (pid {process.pid}) was killed by {name}{why}"
    return f"the env worker (pid {process.pid}) died (exit code {code})"


def _kill(process: mp.process.BaseProcess) -> None:
    if process.is_alive():
        process.terminate()
        process.join(CLOSE_TIMEOUT_S)
    if process.is_alive():
        process.kill()
        process.join()


def _serve(conn: Any, envs: list[Any], stack: torch.Tensor, step_group: Callable[..., tuple], threads: int) -> None:
    # A scheduler's preemption sends SIGTERM to the whole process group (SLURM's scancel, `kill -TERM -PGID`).
    # The main process then finishes its iteration and saves, which needs this worker: the worker ignores
    # the signal and ends when the main process closes it, or when its pipe reaches EOF.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    torch.set_num_threads(threads)
    try:
        while True:
            try:
                message = conn.recv()
            except EOFError:  # the main process is gone
                break
            if message[0] == "close":
                for env in envs:
                    env.close()
                conn.send(("closed",))
                break
            try:
                if message[0] == "stack":
                    conn.send(("ok", stack.numpy()))
                    continue
                stack, features, *outcome = step_group(envs, stack, message[1])
                conn.send(("ok", features.numpy(), *outcome))
            except Exception as error:  # noqa: BLE001 - every failure goes back to the main process
                conn.send(("error", f"{type(error).__name__}: {error}", traceback.format_exc()))
    finally:
        conn.close()
