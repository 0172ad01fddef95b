"""A stream's evaluations in worker processes: the entries of one row of R (and the zero-shot row b) are independent
simulations, each of them bound by one CPU core on a GPU (eager torch ops and kernel launches for 128 small worlds,
`run_episodes`), so W processes on one GPU run W of them at once.

Each task has one worker (task j of the stream goes to worker j % W), which builds that task's evaluation env once
and reseeds it for every later evaluation (`EvalEnvs`), as the stream's own process does. An evaluation is a
deterministic function of its files, task, seed and episode count whatever process runs it
(`tests/test_stream.py` checks pool results against the serial ones, bit for bit on CPU).
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor

_ENVS = None
"""The worker's `EvalEnvs` (one per worker process)."""


def _worker_init(device: str, parent: int) -> None:
    """One torch thread per worker (W workers share the machine's cores), Warp's messages quiet, and an exit as soon
    as the stream's process is gone (a `timeout`-killed stream must not leave workers holding its output pipe)."""
    import torch

    from ..train import EvalEnvs

    global _ENVS
    torch.set_num_threads(1)
    from conquer_sim import quiet_warp

    quiet_warp()
    _ENVS = EvalEnvs(device)

    def watch_parent():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch_parent, daemon=True).start()


def _build(task: str, episodes: int, seed: int) -> float:
    """Build the worker's evaluation env of `task` ahead of its first evaluation (reseeded then, as any reused env);
    seconds."""
    t0 = time.perf_counter()
    _ENVS.start(task, episodes, seed)
    return time.perf_counter() - t0


def _evaluate(skill: str, task: str, backbone: str, episodes: int, device: str, seed: int) -> dict:
    """SR and mean return of one evaluation, its seconds and the seconds its env build took (0: reused)."""
    from ..train import evaluate_skill

    t0 = time.perf_counter()
    r = evaluate_skill(skill, task, episodes, device, seed, backbone, envs=_ENVS)
    return {"sr": r["sr"], "mean_return": r["mean_return"], "seconds": time.perf_counter() - t0,
            "build_s": _ENVS.build_s}


class EvalPool:
    """`workers` single-process executors (spawned: CUDA cannot be forked), each started at its first job."""

    def __init__(self, workers: int, device: str, tasks):
        self.workers, self.device = workers, device
        self._slot = {t: j % workers for j, t in enumerate(dict.fromkeys(tasks))}
        self._executors: dict[int, ProcessPoolExecutor] = {}
        self._builds: list[Future] = []

    def _executor(self, task: str) -> ProcessPoolExecutor:
        slot = self._slot.setdefault(task, len(self._slot) % self.workers)
        if slot not in self._executors:
            self._executors[slot] = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                        initializer=_worker_init,
                                                        initargs=(self.device, os.getpid()))
        return self._executors[slot]

    def prepare(self, episodes: int, seed: int) -> None:
        """Start every worker and build its tasks' envs now, in the background (on a GPU while the stream's process
        trains: the imports, scene builds, solver initialisations, graph captures and any first-use kernel compiles
        of a row's evaluations then overlap training instead of following it)."""
        for task in list(self._slot):
            self._builds.append(self._executor(task).submit(_build, task, episodes, seed))

    def builds_in_flight(self) -> set[Future]:
        """The env builds of `prepare` that have not finished yet."""
        return {f for f in self._builds if not f.done()}

    def submit(self, skill: str, task: str, backbone: str, episodes: int, seed: int) -> Future:
        for f in self._builds:  # a failed build raises here, not as a puzzling evaluation error later
            if f.done():
                f.result()
        return self._executor(task).submit(_evaluate, skill, task, backbone, episodes, self.device, seed)

    def close(self, finish: bool = True) -> None:
        """Stop the workers: after their jobs in flight (`finish`), or at once (a stream ending on an error or a
        SIGTERM must not wait for an env build; the executor offers no public way to stop its processes)."""
        for ex in self._executors.values():
            if not finish:
                for proc in list((ex._processes or {}).values()):
                    proc.terminate()
            ex.shutdown(wait=True, cancel_futures=True)
        self._executors.clear()
        self._builds.clear()
