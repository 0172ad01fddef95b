"""`conquer stream`: the paper's Algorithm 1 (retrieve -> adapt -> update over a task stream) and Algorithm 2
(routing evaluation after every stage), with the baselines in the same harness and budget.

Stages: `base` (train theta on `base_tasks`, fresh or warm-started from `base_init`, then the backbone's zero-shot
SR b_j on every task), then one stage per task i: initialise the adapter (method rule), train it with MAPPO for
`budget` iterations, describe K rollouts, update-or-insert in the library (methods with one shared policy keep
none), and evaluate every task j to fill row i of R (and of the task-aware matrix). A stage's skill runs on the
stream's theta (`state.json`'s `backbone`, the base stage's `backbone.safetensors`; `conquer eval --skill ...
--backbone` it).
Each finished stage is committed to `state.json` atomically; a killed run re-runs the unfinished stage from
scratch (its directory is removed and the library restored from the stage's backup), so a resumed run ends with
the same library and R as an uninterrupted one with the same seed. Evaluations are memoised by content (`success_rate`).
"""

from __future__ import annotations

import dataclasses
import json
import random
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..mappo import MappoConfig, comparable_mappo
from ..skills import BACKBONE_FORMAT, SKILL_FORMAT, read_artifact, tensor_hash, write_skill_file
from ..train import (BASE_MIX, EvalEnvs, TrainConfig, card_name, config_changes, describe_changes, evaluate_skill,
                     latest_checkpoint, train, write_json)
from . import metrics

STREAMS = {
    "canonical14": ("1d-cube-flat", "1d-cube-rough", "1d-cuboid-flat", "1d-cuboid-rough", "1d-tri-flat",
                    "1d-tri-rough", "2d-cuboid-flat", "2d-cuboid-rough", "2d-tri-flat", "2d-tri-rough",
                    "3d-cuboid-flat", "3d-cuboid-rough", "3d-tri-flat", "3d-tri-rough"),
    "point-mini": ("1d-cube-flat-point-mini", "2d-cuboid-flat-point-mini", "1d-tri-flat-point-mini",
                   "3d-cuboid-flat-point-mini"),
}
"""Named streams (a stream is data: a list of task ids, or a file with one id per line)."""
# the paper's order on the CPU twins; its library answers the canonical query files (`backtest.same_task`)
STREAMS["canonical14-point-mini"] = tuple(f"{t}-point-mini" for t in STREAMS["canonical14"])

METHODS = {
    # method: (training mode, adapter initialisation, evaluation routing)
    "conquer": ("adapter", "retrieved", "semantic"),
    "scratch": ("adapter", "fresh", "task"),
    "multihead": ("head", "fresh", "task"),
    "random": ("adapter", "retrieved", "random"),
    "finetune": ("full", "previous", "shared"),
    "ewc": ("full", "previous", "shared"),
    "multitask": ("full", "previous", "shared"),
}
"""How each method trains and routes. 'task' routing uses the task's own skill (the backbone's zero-shot policy for
tasks not trained yet); 'shared' evaluates the one sequentially trained policy on every task."""


def resolve_stream(stream: str) -> tuple[str, ...]:
    if stream in STREAMS:
        return STREAMS[stream]
    p = Path(stream)
    if p.is_file():
        ids = tuple(line.split("#")[0].strip() for line in p.read_text().splitlines())
        return tuple(i for i in ids if i)
    if "," in stream:
        return tuple(t.strip() for t in stream.split(",") if t.strip())
    from conquer_sim.tasks import get_task

    try:
        return (get_task(stream).task_id,)  # a one-task stream
    except (KeyError, ValueError):
        pass
    raise ValueError(f"--stream {stream!r}: use one of {sorted(STREAMS)}, a task id, a comma-separated list of task "
                     "ids, or a file with one task id per line")


def device_tag(device: str) -> str:
    """A device as a file name's part ('cuda:1' -> 'cuda1'): `evals-<tag>.json`, `transfer-<tag>.json`."""
    return device.replace(":", "")


def stream_eta(wall_s: float, done: int, remaining: int) -> float:
    """Seconds left (s) before any task stage has finished: the mean wall time of the finished stages, over every
    call of the stream (`wall_s` of state.json), times the stages left."""
    return remaining * wall_s / max(1, done)


def iteration_seconds_guess(finished: list[tuple[int, str, float]], agents: int, terrain: str) -> float:
    """Guessed training seconds per iteration (s) of a task stage with `agents` robots in all (worlds x robots per
    world) on `terrain`, from the finished task stages' (agents, terrain, s per iteration): their mean where agents
    and terrain match; else, on the same terrain, a least-squares line in the agent count (proportional to it while
    one count is known); else the mean over all finished stages per agent, times the agents.
    Why agents: on the GPU a 2-robot rough stage cost 1.7x a 1-robot one per iteration (stop 46), and the 3-robot
    stages, at 2048 worlds instead of 4096, ran at 0.64 s against 0.69-0.83 s for the 2-robot flat ones (stop 48):
    the time follows the robots simulated, not the team size."""
    same = [s for n, t, s in finished if (n, t) == (agents, terrain)]
    if same:
        return float(np.mean(same))
    on_terrain = [(n, s) for n, t, s in finished if t == terrain]
    if len({n for n, _ in on_terrain}) >= 2:
        slope, intercept = np.polyfit([n for n, _ in on_terrain], [s for _, s in on_terrain], 1)
        return float(max(intercept + slope * agents, min(s for _, s in on_terrain)))
    pool = on_terrain or [(n, s) for n, _, s in finished]
    return float(np.mean([s / n for n, s in pool]) * agents)


def stream_eta_by_task(finished: list[tuple[int, str, float]], remaining: list[tuple[int, str]], iterations: int,
                       evaluation_s: float) -> float:
    """Seconds left (s): each remaining task stage's (agents, terrain) guessed training time
    (`iteration_seconds_guess` times `iterations`) plus `evaluation_s`, the mean seconds a finished stage spent after
    training (its own evaluation, library update and row of R). Environment builds and compiles of later calls are
    not counted."""
    return sum(iterations * iteration_seconds_guess(finished, n, t) + evaluation_s for n, t in remaining)


@dataclass
class StreamConfig:
    stream: str
    tasks: tuple[str, ...]
    method: str = "conquer"
    budget: int = 500
    """MAPPO iterations per task (the paper: 500)."""
    seed: int = 0
    device: str = "cpu"
    num_envs: int | None = None
    base_tasks: tuple[str, ...] = ()
    """Tasks of the base-training mix for theta (default: the stream's tasks with distinct robot counts)."""
    base_iterations: int = 500
    """Iterations of base training (0: theta is `base_init` unchanged, e.g. the shipped point-mini backbone)."""
    base_init: str | None = None
    """Backbone file base training starts from (default: a fresh theta). The GPU stream warm-starts theta from
    the committed 1d-cube-flat base run, so the mix's budget goes to the 2- and 3-robot tasks; the CPU demo uses
    the shipped `POINT_MINI_BACKBONE` with 0 base iterations."""
    eval_episodes: int = 128
    eval_seed: int = 10_000
    descriptions: int = 16
    """K descriptions per skill."""
    tau: float | None = None
    """Duplicate gate (default: the library's calibrated value for its embedder)."""
    embedder: str = "minilm"
    ewc_lambda: float = 0.01
    """`ewc`'s penalty weight on the per-sample Fisher: the choice of `benchmarks/ewc_lambda.py`'s sweep on the Go2
    stream's first transition under its plasticity rule (stop 52, H200; `benchmarks/results/ewc_lambda/sweep.json`),
    and again on stage 02, where `finetune` forgets, under the mean-SR rule (stop 53, H200;
    `benchmarks/results/ewc_lambda_stage02/sweep.json`)."""
    ewc_decay: float = 0.9
    multitask_round: int = 0
    """Iterations per task per round for `multitask` (0: budget // 5)."""
    resume_within_stage: bool = False
    """Continue an interrupted stage's training from its last rsl-rl checkpoint instead of restarting the stage (for
    GPU calls shorter than one stage; the resumed stage is then not bit-identical to an uninterrupted one)."""
    eval_workers: int = 1
    """Worker processes for the evaluations of a row of R (`eval_pool`; 1: in the stream's process). Speed only:
    any count gives the same results, and a run resumes under another."""
    eval_stall_s: float = 300.0
    """Seconds the worker pool may go without finishing an evaluation or one of its env builds (first-use kernel
    compiles included) before the stream takes it for hung: it stops the workers and evaluates the rest in its own
    process. A hung worker then costs one stall instead of the call, where the call's limit leaves room for it
    (gpu_stream.sh's default LIMIT is 480 s; shorter calls want a shorter stall). Speed only."""
    stage_init_std: float | None = None
    """Action std every task stage's policy starts from (`TrainConfig.init_std`; None: the retrieved skill's, or the
    backbone's for a fresh adapter)."""
    mappo: MappoConfig = field(default_factory=MappoConfig)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["tasks"], d["base_tasks"] = list(self.tasks), list(self.base_tasks)
        return d


METHOD_SETTINGS = {"ewc_lambda": "ewc", "ewc_decay": "ewc", "multitask_round": "multitask"}
"""Config keys only one method reads: another method's run resumes whatever they say (a changed default of
`ewc_lambda`, 5000 until stop 52, leaves the committed `conquer` and `finetune` runs resumable)."""


def _comparable(config: dict) -> dict:
    """A stream config as a resume compares it: without the device, the evaluation workers and the PPO settings that
    change speed, not results, nor the settings of other methods (`METHOD_SETTINGS`), and with PPO settings added
    after the run began read as their defaults (`comparable_mappo`)."""
    c = {k: v for k, v in config.items() if k not in ("device", "eval_workers", "eval_stall_s")
         and METHOD_SETTINGS.get(k, config["method"]) == config["method"]}
    c["mappo"] = comparable_mappo(c.get("mappo"))
    return c


BASE_SETTINGS = ("base_tasks", "base_iterations", "base_init", "seed", "num_envs", "mappo")
"""The config keys a base stage depends on: `--base-from` takes another run's base stage only where they agree."""


def _content_digest(path, fmt: str) -> str:
    """16 hex of the content hash of an artifact's tensors (checked against them on reading). Not of the file's
    bytes: safetensors writes its metadata in a random order, so a skill file rewritten from the library (a routing
    file) has other bytes for the same skill."""
    return read_artifact(path, fmt)[1]["content_sha256"][:16]


def default_base_tasks(tasks) -> tuple[str, ...]:
    """One task per robot count in the stream (first occurrence), so theta sees 1, 2 and 3 robots."""
    from conquer_sim.tasks import get_task

    seen, out = set(), []
    for t in tasks:
        n = get_task(t).num_robots
        if n not in seen:
            seen.add(n)
            out.append(t)
    return tuple(out)


class EvaluationsDeferred(SystemExit):
    """A call's `time_limit_s` would end in a stage's evaluations: the stream stops before them, with exit status
    0 and the stage's training done (kept), and the next call evaluates the stage."""


class Stream:
    """One resumable stream run in `out`. `time_limit_s`: seconds this call may run (a GPU call's limit); a task
    stage whose training ends with less time left than the last stage's evaluations took stops there
    (`EvaluationsDeferred`) instead of being cut off with its evaluations in flight, which would lose them all.
    A GPU stream resumes a stage within it, so the next call keeps the training (a CPU stream retrains the stage).
    Speed only: the results are the same with any limit."""

    def __init__(self, cfg: StreamConfig, out, log=print, base_from=None, time_limit_s: float | None = None):
        if cfg.method not in METHODS:
            raise ValueError(f"--method {cfg.method!r}: use one of {sorted(METHODS)}")
        if cfg.base_iterations == 0 and not cfg.base_init:
            raise ValueError("--base-iterations 0 uses the --base-init backbone as theta unchanged: pass --base-init")
        self.cfg, self.out, self.log = cfg, Path(out).resolve(), log
        self.base_from = None if base_from is None else Path(base_from)
        self.time_limit_s = time_limit_s
        self.mode, self.init_rule, self.routing = METHODS[cfg.method]
        if not cfg.base_tasks:
            from conquer_sim.tasks import is_point_mini

            cfg.base_tasks = default_base_tasks(cfg.tasks) if all(is_point_mini(t) for t in cfg.tasks) \
                else BASE_MIX
        self.state_path = self.out / "state.json"
        self.state = self._open_state()
        self._embedder = None
        self._library = None
        self._evals_path = self.out / "evals.json"
        self._evals = json.loads(self._evals_path.read_text()) if self._evals_path.is_file() else {}
        self._eval_envs = EvalEnvs(cfg.device)
        self._pool = None
        self._wall_mark = self._call_start = time.perf_counter()  # the call's clock for `time_limit_s`

    @classmethod
    def open(cls, out, log=print) -> "Stream":
        """The stream run in `out`, with the config it was started with."""
        path = Path(out) / "state.json"
        if not path.is_file():
            raise FileNotFoundError(f"{out} holds no stream run (no state.json)")
        c = dict(json.loads(path.read_text())["config"])
        c["tasks"], c["base_tasks"] = tuple(c["tasks"]), tuple(c["base_tasks"])
        c["mappo"] = MappoConfig(**c["mappo"])
        return cls(StreamConfig(**c), out, log=log)

    # ---- state -------------------------------------------------------------------------------------------------
    def _open_state(self) -> dict:
        cfg_json = self.cfg.to_json()
        if self.state_path.is_file():
            state = json.loads(self.state_path.read_text())
            stored, now = _comparable(state["config"]), _comparable(cfg_json)
            changed = config_changes(stored, now)
            only = next(iter(changed.items())) if len(changed) == 1 else None
            if only and (line := self._unused_setting_change(state, *only)):
                key, (_, new) = only
                self.log(f"[stream] {line}")
                state["config"][key] = new
                write_json(self.state_path, state)
            elif changed:
                raise ValueError(f"{self.out} holds a stream run with another config; refusing to resume: "
                                 + describe_changes(changed) + " (use another --out or the same arguments)")
            return state
        self.out.mkdir(parents=True, exist_ok=True)
        state = {"config": cfg_json, "done": [], "b": None, "R": [], "R_task": [], "skills": {}, "routes": [],
                 "library_actions": [], "card": card_name(self.cfg.device), "wall_s": 0.0}
        write_json(self.state_path, state)
        return state

    def _unused_setting_change(self, state: dict, key: str, change: tuple) -> str | None:
        """The log line for a resume's one changed setting that no result depends on yet, else None (refused): more
        base iterations while the base stage is unfinished (its training continues); `ewc`'s lambda before a
        penalised stage has begun (stage 00 trains and folds its Fisher without it; `_comparable` leaves lambda out
        for the other methods)."""
        old, new = change
        if key == "base_iterations" and "base" not in state["done"] and new > old:
            return f"base training raised from {old} to {new} iterations (base stage unfinished)"
        penalised_begun = len(self.cfg.tasks) > 1 and (self.out / "stages" / f"01-{self.cfg.tasks[1]}").exists()
        if key == "ewc_lambda" and not penalised_begun:
            return f"ewc lambda changed from {old} to {new} (no penalised stage begun)"
        return None

    def _stage_cards(self, stage: str) -> str:
        """The cards a stage ran on: every card its training ran on (a stage resumed on another machine has several,
        from its runs' `summary.json`) and this one, which evaluated it."""
        cards = [c["card"] for p in sorted((self.out / "stages" / stage).glob("**/summary.json"))
                 for c in json.loads(p.read_text()).get("cards", [])]
        return ", ".join(dict.fromkeys(cards + [card_name(self.cfg.device)]))

    def _save_wall_time(self) -> None:
        """Add the seconds since the last record to `wall_s` in state.json, the rest of the file left as the last
        finished stage wrote it (the state in memory may hold an unfinished stage's route or row)."""
        on_disk = json.loads(self.state_path.read_text())
        on_disk["wall_s"] += time.perf_counter() - self._wall_mark
        write_json(self.state_path, on_disk)

    def _commit(self, stage: str) -> None:
        """Record a finished stage (and the wall time since the last record) in state.json, then summary.json, so a
        stream cut off in a later stage still reports the stages it finished."""
        self.state["done"].append(stage)
        self.state.setdefault("stage_cards", {})[stage] = self._stage_cards(stage)
        now = time.perf_counter()
        self.state["wall_s"] += now - self._wall_mark
        self._wall_mark = now
        write_json(self.state_path, self.state)
        self.write_summary()
        backup = self.out / f"library.before-{stage}"
        if backup.exists():
            shutil.rmtree(backup)
        for kept in self._ewc_backups(stage):
            kept.unlink(missing_ok=True)

    def _begin(self, stage: str) -> Path:
        """Fresh directory for `stage` (a partial one from a killed run is removed; the library is restored)."""
        d = self.out / "stages" / stage
        if d.exists() and not self.cfg.resume_within_stage:
            shutil.rmtree(d)
        backup = self.out / f"library.before-{stage}"
        lib = self.out / "library"
        absent = backup / "NO_LIBRARY"  # the stage began before any library existed
        if backup.exists():  # killed mid-stage: undo its library writes
            if lib.exists():
                shutil.rmtree(lib)
            if not absent.exists():
                shutil.copytree(backup, lib)
            self._library = None
        elif lib.exists():
            shutil.copytree(lib, backup)
        else:
            backup.mkdir(parents=True)
            absent.touch()
        if self.cfg.method == "ewc":
            self._restore_or_keep_ewc(stage)
        return d

    def _ewc_backups(self, stage: str) -> tuple[Path, Path]:
        """(copy of ewc.safetensors as `stage` found it, marker that it found none)."""
        return self.out / f"ewc.before-{stage}.safetensors", self.out / f"ewc.before-{stage}.none"

    def _restore_or_keep_ewc(self, stage: str) -> None:
        """EWC's consolidated Fisher as `stage` found it: restored when a killed run of the stage had folded its
        Fisher in already (folding it again would count the task twice), else kept for that case."""
        from ..library import atomic_write_bytes  # a copy cut short must not pass for the file

        ewc = self.out / "ewc.safetensors"
        backup, none = self._ewc_backups(stage)
        if backup.exists():
            atomic_write_bytes(ewc, backup.read_bytes())
        elif none.exists():
            ewc.unlink(missing_ok=True)
        elif ewc.exists():
            atomic_write_bytes(backup, ewc.read_bytes())
        else:
            none.touch()

    # paths in state.json and evals.json are relative to the run directory, so a run moves between machines (a GPU
    # call's $OUT, a checkout's results/) and resumes or reports there; an absolute path is used as it is
    def _rel(self, path) -> str:
        p = Path(path).resolve()
        return str(p.relative_to(self.out)) if p.is_relative_to(self.out) else str(p)

    def _abs(self, path: str) -> str:
        return str(self.out / path)

    @property
    def backbone(self) -> str:
        """theta's file (the base stage's output)."""
        return self._abs(self.state["backbone"])

    def skill_of(self, task: str) -> str | None:
        """The skill file trained on `task`, None before its stage."""
        rel = self.state["skills"].get(task)
        return None if rel is None else self._abs(rel)

    def _resumable(self, run_dir: Path) -> bool:
        return self.cfg.resume_within_stage and (run_dir / "config.json").is_file()

    # ---- semantics -----------------------------------------------------------------------------------------------
    @property
    def embedder(self):
        if self._embedder is None:
            from ..semantics.embedder import get_embedder

            self._embedder = get_embedder(self.cfg.embedder)
        return self._embedder

    @property
    def library(self):
        if self._library is None:
            from ..library import SkillLibrary

            self._library = SkillLibrary(self.out / "library", self.embedder.name, dim=self.embedder.dim,
                                         tau=self.cfg.tau)
        return self._library

    def query(self, task: str) -> np.ndarray:
        """q^init: the pre-execution instruction of the task (describer) embedded; the text is kept in the state
        (`query_texts`, the latest per task), so the summary records the queries the stream used."""
        from conquer_sim.tasks import get_task

        from ..semantics.describer import FactsDescriber, TaskFacts, default_describer

        spec = get_task(task)
        describer = default_describer()
        text = describer.instruction(TaskFacts.from_spec(spec), instruction=spec.instruction)
        if not text:
            text = FactsDescriber().instruction(TaskFacts.from_spec(spec), instruction=spec.instruction)
        self.state.setdefault("query_texts", {})[task] = text
        return self.embedder.embed([text])[0]

    # ---- the run -------------------------------------------------------------------------------------------------
    def run(self) -> dict:
        self._wall_mark = time.perf_counter()
        joint = self.cfg.method == "multitask"
        stages = ["base"] + (["joint"] if joint else [f"{i:02d}-{t}" for i, t in enumerate(self.cfg.tasks)])
        if self.cfg.eval_workers > 1 and any(s not in self.state["done"] for s in stages):
            self._open_pool().prepare(self.cfg.eval_episodes, self.cfg.eval_seed)
        try:
            self._run_stages(stages)
        except BaseException:  # a SIGTERM'd stage (`StopRequested`) included: its seconds count in wall_s too
            self.close(finish=False)
            self._save_wall_time()
            raise
        self.close()
        return self.write_summary()

    def _run_stages(self, stages: list[str]) -> None:
        for k, stage in enumerate(stages):
            if stage in self.state["done"]:
                continue
            elapsed = time.perf_counter() - self._call_start  # the clock `time_limit_s` reads
            self.log(f"[stream] stage {k}/{len(stages) - 1} {stage} ({self.cfg.method}); "
                     f"{elapsed:.0f} s this call")
            if stage == "base":
                self._base_stage()
            elif stage == "joint":
                self._joint_stage()
            else:
                self._task_stage(k - 1)
            self._commit(stage)
            self.log(f"[stream] finished {stage}; ETA {self._eta(stages):.0f} s")

    def _eta(self, stages: list[str]) -> float:
        """Seconds left (s) in the stream: by task (`stream_eta_by_task`, from the finished task stages' training
        seconds per iteration in their `train/summary.json`) once one has finished, else by stage (`stream_eta`)."""
        from conquer_sim.tasks import get_task

        finished = []
        for stage in self.state["done"]:
            summary = self.out / "stages" / stage / "train" / "summary.json"
            if stage in ("base", "joint") or not summary.is_file():
                continue
            train = json.loads(summary.read_text())
            spec = get_task(stage.split("-", 1)[1])
            agents = train["num_worlds"] * spec.num_robots
            finished.append((agents, spec.terrain.kind, train["train_s"] / train["iterations"]))
        left = [s for s in stages if s not in self.state["done"]]
        if not finished or any(s in ("base", "joint") for s in left):
            return stream_eta(self.state["wall_s"], len(self.state["done"]), len(left))
        specs = [get_task(s.split("-", 1)[1]) for s in left]
        remaining = [((self.cfg.num_envs or p.default_num_envs) * p.num_robots, p.terrain.kind) for p in specs]
        return stream_eta_by_task(finished, remaining, self.cfg.budget,
                                  float(np.mean(self.state.get("evaluation_seconds") or [0.0])))

    def _train_cfg(self, tasks, mode, iterations, backbone=None, init=None, init_std=None) -> TrainConfig:
        # the stream evaluates every skill itself (eval_episodes=0); a stage that may be resumed on a GPU writes its
        # summary at every checkpoint, so the throughput of a stage spread over several calls is complete
        chunk = self.cfg.mappo.save_interval if self.cfg.resume_within_stage else 0
        return TrainConfig(tasks=tuple(tasks), mode=mode, num_envs=self.cfg.num_envs, iterations=iterations,
                           seed=self.cfg.seed, device=self.cfg.device, backbone=backbone, init_skill=init,
                           eval_every=chunk, eval_episodes=0, init_std=init_std, mappo=self.cfg.mappo)

    def _base_stage(self) -> None:
        d = self._begin("base")
        if self.base_from is None:
            train(self._train_cfg(self.cfg.base_tasks, "base", self.cfg.base_iterations, self.cfg.base_init), d,
                  log=self.log, resume=self._resumable(d))
        else:
            self._take_base(d)
        self.state["backbone"] = self._rel(d / "backbone.safetensors")
        self.state["base_skill"] = self._rel(d / "skill.safetensors")
        base_skill = self._abs(self.state["base_skill"])
        pairs = [(base_skill, t) for t in self.cfg.tasks]
        if self.base_from is not None:  # the source's memo of the base skill: b without re-simulating it
            self._adopt_evals(self.base_from, pairs)
        self.evaluate_many(pairs)
        self.state["b"] = [self.success_rate(base_skill, t) for t in self.cfg.tasks]

    def _take_base(self, d: Path) -> None:
        """Copy another stream run's finished base stage (`--base-from`) into `d` instead of training theta: streams
        that differ only after the base stage (another method, `stage_init_std`, budget) then share theta and b, and
        a GPU stream started over skips the base training it already paid for. Refused unless the source finished
        its base stage with the settings that stage depends on (`BASE_SETTINGS`)."""
        src = self.base_from  # recorded as given (a path in the checkout moves with the run)
        if not (src / "state.json").is_file():
            raise FileNotFoundError(f"--base-from {src}: no stream run there (no state.json)")
        src_state = json.loads((src / "state.json").read_text())
        if "base" not in src_state["done"]:
            raise ValueError(f"--base-from {src}: its base stage is not finished")
        theirs, mine = _comparable(src_state["config"]), _comparable(self.cfg.to_json())
        differ = config_changes(theirs, mine, BASE_SETTINGS)
        if differ:
            raise ValueError(f"--base-from {src}: its base stage was made with other settings: "
                             + describe_changes(differ) + " (pass the same ones)")
        shutil.copytree(src / "stages" / "base", d, dirs_exist_ok=True, ignore=shutil.ignore_patterns("model_*.pt"))
        self.state["base_from"] = str(src)
        self.log(f"[stream] base stage taken from {src} (theta and the base skill; no base training)")

    def _adopt_evals(self, src: Path, pairs) -> None:
        """Memo entries of `pairs` that the stream run in `src` measured (keys are content digests, so they hold here
        too), unless it ran on another kind of device."""
        src_device = json.loads((src / "state.json").read_text())["config"]["device"]
        if src_device.split(":")[0] != self.cfg.device.split(":")[0]:
            self.log("[stream] its evaluations ran on another kind of device: b is measured again here")
            return  # a CUDA and a CPU simulation of the same episodes differ; the memo does not know the device
        src_evals = json.loads((src / "evals.json").read_text()) if (src / "evals.json").is_file() else {}
        for skill, task in pairs:
            key = self._eval_key(skill, task)
            if key in src_evals and key not in self._evals:
                self._evals[key] = {**src_evals[key], "skill": self._rel(skill)}
        write_json(self._evals_path, self._evals)

    def success_rate(self, skill: str, task: str, facts: bool = False):
        """SR of a skill on a task (fixed evaluation seed); the mean return goes to `self._last_return`.

        On CPU an evaluation is a deterministic function of (skill tensors, backbone tensors, task and its physics
        (`physics_fingerprint`), seed, episodes); on a GPU it is only up to atomics-order noise (the same skill and
        seeds: 92 and 96 of 128 on one H100, README). Its SR and return are memoised in `evals.json` (written at once;
        a killed run keeps them), so an unchanged old skill is not re-simulated in every later row of R, and a
        memoised value is what every later row reads (R_Ti = R_ii on a GPU too). On a GPU an evaluation runs up to
        1000 eager control steps; its env is built once per task and reused (`EvalEnvs`).
        `facts` (the stage's own rollouts for the describer) always simulates."""
        key = self._eval_key(skill, task)
        if not facts and key in self._evals:
            hit = self._evals[key]
            self._last_return = hit["mean_return"]
            return hit["sr"]
        t0 = time.perf_counter()
        r = evaluate_skill(skill, task, self.cfg.eval_episodes, self.cfg.device, self.cfg.eval_seed, self.backbone,
                           facts=facts, envs=self._eval_envs)
        self._remember(key, skill, task, r, time.perf_counter() - t0, self._eval_envs.build_s)
        return r if facts else r["sr"]

    def _remember(self, key: str, skill: str, task: str, r: dict, seconds: float, build_s: float) -> None:
        built = f", env built in {build_s:.1f} s" if build_s else ""
        self.log(f"[eval] {task} with {self._rel(skill)}: SR {r['sr']:.3f} ({seconds:.1f} s{built})")
        self._last_return = r["mean_return"]
        self._evals[key] = {"sr": r["sr"], "mean_return": r["mean_return"], "skill": self._rel(skill), "task": task}
        write_json(self._evals_path, self._evals)

    def evaluate_on(self, device: str) -> None:
        """Evaluate on `device` from now on, with a memo of its own (`evals-<device>.json`; the run's evals.json is
        left as it is): an evaluation's memo key does not name the device, and on a GPU the SR of one skill and seed
        differs from the CPU's (other draws of the episodes, other physics rounding). For studies that read a
        finished run on another machine (`conquer transfer --device`); the run's own stages never do this."""
        if device == self.cfg.device:
            return
        self.close()
        self.cfg = dataclasses.replace(self.cfg, device=device, eval_workers=1)
        self._evals_path = self.out / f"evals-{device_tag(device)}.json"
        self._evals = json.loads(self._evals_path.read_text()) if self._evals_path.is_file() else {}
        self._eval_envs = EvalEnvs(device)

    def _open_pool(self):
        from .eval_pool import EvalPool

        if self._pool is None:
            self._pool = EvalPool(self.cfg.eval_workers, self.cfg.device, self.cfg.tasks)
        return self._pool

    def close(self, finish: bool = True) -> None:
        """End the evaluation worker pool, if one was opened (`finish`: its workers finish what they hold first)."""
        if self._pool is not None:
            self._pool.close(finish=finish)
            self._pool = None

    def evaluate_many(self, pairs) -> None:
        """Memoise the SR of every (skill file, task) pair not memoised yet, `eval_workers` at a time (`EvalPool`);
        `success_rate` then reads them. Each result is written as it arrives (a killed run keeps it)."""
        todo = {}
        for skill, task in pairs:
            todo.setdefault(self._eval_key(skill, task), (skill, task))
        todo = {k: v for k, v in todo.items() if k not in self._evals}
        if self.cfg.eval_workers > 1 and len(todo) > 1:
            try:
                self._evaluate_pooled(todo)
            except Exception as e:  # the pool is speed only: a worker that cannot start, build or finish, or hangs,
                # must not end the stream (a GPU call lost to it costs minutes); an error of the evaluation itself
                # recurs below
                self.log(f"[eval] worker pool failed ({type(e).__name__}: {e}); evaluating in the stream's process "
                         f"from now on")
                self.close(finish=False)
                self.cfg.eval_workers = 1
        for key, (skill, task) in todo.items():  # what the pool did not memoise (unused or failed)
            if key not in self._evals:
                self.success_rate(skill, task)

    def _evaluate_pooled(self, todo: dict) -> None:
        """`todo`'s evaluations in the `EvalPool`, each memoised as it arrives; `TimeoutError` when neither an
        evaluation nor a worker's env build finishes for `eval_stall_s` (a cold pool's workers that still build and
        compile make progress; a hung one makes none: at stop 41 a fresh H100's 14 workers finished no evaluation in
        150 s, and the row's later pools took 83-94 s)."""
        from concurrent.futures import FIRST_COMPLETED, wait

        t0 = time.perf_counter()
        pool = self._open_pool()
        futures = {pool.submit(skill, task, self.backbone, self.cfg.eval_episodes, self.cfg.eval_seed): k
                   for k, (skill, task) in todo.items()}
        pending, builds = set(futures), pool.builds_in_flight()
        while pending:
            done, _ = wait(pending | builds, timeout=self.cfg.eval_stall_s, return_when=FIRST_COMPLETED)
            if not done:
                raise TimeoutError(f"no evaluation or env build finished in {self.cfg.eval_stall_s:g} s "
                                   f"({len(pending)} left)")
            builds -= done
            for f in done & pending:
                r = f.result()
                skill, task = todo[futures[f]]
                self._remember(futures[f], skill, task, r, r["seconds"], r["build_s"])
            pending -= done
        self.log(f"[eval] {len(todo)} evaluations in {min(len(todo), self.cfg.eval_workers)} worker processes: "
                 f"{time.perf_counter() - t0:.1f} s")

    def _eval_key(self, skill: str, task: str) -> str:
        return self._eval_key_of(_content_digest(skill, SKILL_FORMAT), task)

    def _eval_key_of(self, skill_digest: str, task: str) -> str:
        """The memo key of an evaluation, from the skill's tensor digest (16 hex of `tensor_hash`)."""
        from conquer_sim.scene import physics_fingerprint
        from conquer_sim.tasks import get_task

        return (f"{skill_digest}|{_content_digest(self.backbone, BACKBONE_FORMAT)}|{task}|"
                f"{physics_fingerprint(get_task(task))}|{self.cfg.eval_seed}|{self.cfg.eval_episodes}")

    def measured_sr(self, source_task: str, task: str, simulate: bool = False) -> float | None:
        """The SR this stream measured for the library entry of `source_task` (its current revision, as routing
        evaluated it) on `task`, or for `task`'s own skill when the two are the same; None if it never ran that
        evaluation, unless `simulate` runs it now (with the stream's episodes and seed, memoised in `evals.json`).
        Without `simulate` nothing is written into the run: an entry's memo key comes from its tensors in the
        library."""
        own = self.skill_of(task) if source_task == task else None
        if own:
            if not Path(own).is_file():
                return None
            if simulate:  # the memo when there is one, else a simulation
                return self.success_rate(own, task)
            digest = _content_digest(own, SKILL_FORMAT)
        else:
            entry_id = self.state.get("entry_of_task", {}).get(source_task)
            if entry_id is None:
                return None
            entry = self.library.get(entry_id)
            if simulate:
                return self.success_rate(str(self.routing_file(entry)), task)
            digest = tensor_hash(self.library.load_tensors(entry.id))[:16]  # as the routing file would carry
        hit = self._evals.get(self._eval_key_of(digest, task))
        return None if hit is None else hit["sr"]

    def _task_stage(self, i: int) -> None:
        task = self.cfg.tasks[i]
        d = self._begin(f"{i:02d}-{task}")
        init, route = self._init_skill(i, d)
        cfg = self._train_cfg([task], self.mode, self.cfg.budget, self.backbone, init, self.cfg.stage_init_std)
        ewc = self._ewc_penalty() if self.cfg.method == "ewc" else None
        train(cfg, d / "train", log=self.log, regularizer=ewc, resume=self._resumable(d / "train"),
              copy_backbone=False)
        skill = str(d / "train" / "skill.safetensors")
        self._defer_evaluations_past_the_limit(i)
        t0 = time.perf_counter()
        if self.cfg.method == "ewc":
            self._ewc_consolidate(skill, task, d)
        self.state["skills"][task] = self._rel(skill)
        own = self.success_rate(skill, task, facts=True)
        self._own_return = own["mean_return"]
        self._library_update(i, task, skill, own, d, route)
        self._evaluate_row(i, own["sr"])
        self.state.setdefault("evaluation_seconds", []).append(time.perf_counter() - t0)

    def _defer_evaluations_past_the_limit(self, i: int) -> None:
        """Raise `EvaluationsDeferred` when `time_limit_s` leaves less than the last task stage's evaluations took
        (`ewc`'s Fisher consolidation, its own evaluation, library update and row of R; `evaluation_seconds` in
        state.json, None before any).
        At stop 44 two of four GPU calls ended in a row, losing about 45-60 s of evaluations each (reckoned from
        the calls' stage starts and iteration times)."""
        spent = self.state.get("evaluation_seconds")
        if self.time_limit_s is None or not spent:
            return
        left = self.time_limit_s - (time.perf_counter() - self._call_start)
        if left < spent[-1]:
            self.log(f"[stream] stage {i:02d} trained; its evaluations took {spent[-1]:.0f} s last time and "
                     f"{left:.0f} s of the call's limit are left: the next call evaluates it")
            raise EvaluationsDeferred(0)

    def _init_skill(self, i: int, d: Path):
        """(skill file to initialise from or None, retrieval record)."""
        if self.init_rule == "fresh" or (self.init_rule == "retrieved" and len(self.library) == 0):
            return None, {"task": self.cfg.tasks[i], "source": None}
        if self.init_rule == "previous":
            prev = self.skill_of(self.cfg.tasks[i - 1]) if i > 0 else None
            return prev, {"task": self.cfg.tasks[i], "source": "previous"}
        entry, dist = self.library.retrieve(self.query(self.cfg.tasks[i]))
        path = d / "init_skill.safetensors"
        self.write_entry_skill(entry, path)
        return str(path), {"task": self.cfg.tasks[i], "source": entry.id, "source_task": entry.task_id,
                           "distance": float(dist)}

    def routing_file(self, entry) -> Path:
        """The skill file of a library entry's current revision that routing evaluates (`stages/routing/`), written
        from the library when missing (gpu_stream.sh leaves the folder out of the results it returns). A rewritten
        file holds the same tensors, hence the same memo key (`_content_digest`), though not the same bytes."""
        path = self.out / "stages" / "routing" / f"{entry.id}-r{entry.revision}.safetensors"
        if not path.exists():
            self.write_entry_skill(entry, path)
        return path

    def write_entry_skill(self, entry, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_skill_file(path, self.library.load_tensors(entry.id), entry.metadata["skill_meta"])

    def _library_update(self, i, task, skill, own, d, route) -> None:
        """Describe the stage's rollouts and update-or-insert its skill; methods that pass one shared policy along
        the stream (`finetune`, `ewc`) keep no library, as the paper's: nothing retrieves or routes there, and each
        entry would be a second copy of the stage's full-parameter skill (0.9 MB on the Go2)."""
        from conquer_sim.tasks import get_task

        from ..semantics.describer import RolloutFacts, describe_skill

        self.state["routes"].append(route)
        if self.routing == "shared":
            return
        spec = get_task(task)
        rollouts = [RolloutFacts.from_spec(spec, **f) for f in own["facts"]]
        desc = describe_skill(rollouts, K=self.cfg.descriptions)
        tensors, meta = read_artifact(skill, SKILL_FORMAT)
        metadata = {"task": spec.to_dict(), "task_id": task, "team_size": spec.num_robots, "stage": i,
                    "method": self.cfg.method, "backbone_hash": meta["backbone_hash"], "skill_meta": meta,
                    "training": {"budget": self.cfg.budget, "sr_own": own["sr"], "seed": self.cfg.seed},
                    "parent_skill": route.get("source"), "descriptions": desc.to_dict()}
        if self.routing in ("task", "shared"):  # no semantic gate: every task keeps its own entry
            result = self.library.update_or_insert(tensors, metadata, self.embedder.embed(desc.texts), desc.texts,
                                                   tau=1e-12)
        else:
            result = self.library.update_or_insert_texts(self.embedder, tensors, metadata, desc.texts,
                                                         tau=self.cfg.tau)
        self.state["library_actions"].append({"task": task, "action": result.action, "entry": result.entry_id,
                                              "distance": result.distance, "nearest": result.nearest_id})
        self.state.setdefault("entry_of_task", {})[task] = result.entry_id

    def _evaluate_row(self, i: int, own_sr: float) -> None:
        """Row i of R (the method's routing) and of the task-aware matrix (each trained task's own skill). The row's
        evaluations are planned first and run together (`evaluate_many`), then read from the memo."""
        rng = random.Random(self.cfg.seed * 1000 + i)
        plan = []  # per task: (skill of the task-aware entry or None, skill the method routes to or None: the same)
        entry_ids = []  # per task: the library entry the method's row uses (None: backbone or the shared policy)
        for j, t in enumerate(self.cfg.tasks):
            own = self.skill_of(t)
            if self.routing == "shared":
                plan.append((None if j == i else self.skill_of(self.cfg.tasks[i]), None))
                entry_ids.append(None)
                continue
            task_skill = own if own and j != i else None
            routed = None
            entry_id = self.state["entry_of_task"].get(t) if own else None
            if self.routing != "task":
                entries = self.library.entries()
                entry = rng.choice(entries) if self.routing == "random" else self.library.retrieve(self.query(t))[0]
                same = own is not None and entry.id == entry_id
                if not (same and entry.metadata.get("task_id") == t):
                    routed = str(self.routing_file(entry))
                entry_id = entry.id
            plan.append((task_skill, routed))
            entry_ids.append(entry_id)
        self.evaluate_many([(s, t) for t, p in zip(self.cfg.tasks, plan) for s in p if s is not None])
        row, row_task, ret_task = [], [], []
        for j, (t, (task_skill, routed)) in enumerate(zip(self.cfg.tasks, plan)):
            own = self.skill_of(t)
            if task_skill is not None:
                task_sr, task_ret = self.success_rate(task_skill, t), self._last_return
            elif j == i:
                task_sr, task_ret = own_sr, self._own_return
            else:  # not trained yet: the backbone's zero-shot policy (task-aware routing)
                task_sr, task_ret = self.state["b"][j], None
            row_task.append(task_sr)
            if self.routing != "shared":
                ret_task.append(task_ret if own else None)
            row.append(task_sr if routed is None else self.success_rate(routed, t))
        self.state["R"].append(row)
        self.state["R_task"].append(row_task)
        self.state.setdefault("return_task", []).append(ret_task)
        self.state.setdefault("eval_routes", {})[str(i)] = entry_ids

    # ---- baselines needing their own training loop ---------------------------------------------------------------
    def _ewc_penalty(self):
        from .baselines import EWCPenalty

        path = self.out / "ewc.safetensors"
        return EWCPenalty.load(path, self.cfg.ewc_lambda) if path.exists() else None

    def _ewc_consolidate(self, skill: str, task: str, d: Path) -> None:
        from .baselines import consolidate_fisher

        consolidate_fisher(self.out / "ewc.safetensors", skill, task, self.backbone, self.cfg.ewc_decay,
                           self.cfg.device, seed=self.cfg.seed)

    def _joint_stage(self) -> None:
        """`multitask`: task-rotating joint training. Rounds of `multitask_round` iterations pass one shared policy
        through all tasks until each task has had `budget` iterations; R is the single row of the final policy.
        Each round starts from the previous round's weights, critic included, and its optimizer (Adam's moments and
        the adaptive learning rate): restarting Adam every few iterations would take its large first steps each time
        (the point-mini demo's 8-iteration rounds: final SR 24% with restarts, below the untrained policy's 59%;
        57% with one optimizer)."""
        d = self._begin("joint")
        per_round = self.cfg.multitask_round or max(1, self.cfg.budget // 5)
        skill, optimizer, spent, r = None, None, 0, 0
        while spent < self.cfg.budget:
            n = min(per_round, self.cfg.budget - spent)
            for t in self.cfg.tasks:
                run = d / f"round{r:02d}-{t}"
                train(self._train_cfg([t], "full", n, self.backbone, skill), run, log=self.log,
                      resume=self._resumable(run), copy_backbone=False, init_optimizer=optimizer)
                skill, optimizer = str(run / "skill.safetensors"), str(latest_checkpoint(run))
            spent, r = spent + n, r + 1
        self.state["skills"]["joint"] = self._rel(skill)
        self.evaluate_many([(skill, t) for t in self.cfg.tasks])
        row = [self.success_rate(skill, t) for t in self.cfg.tasks]
        self.state["R"], self.state["R_task"] = [row], [row]

    # ---- outputs -------------------------------------------------------------------------------------------------
    def write_summary(self) -> dict:
        from ..library import INDEX

        st, cfg = self.state, self.cfg
        R = np.array(st["R"], dtype=float)
        b = np.array(st["b"] or [0.0] * len(cfg.tasks), dtype=float)
        summary = {"stream": cfg.stream, "method": cfg.method, "seed": cfg.seed, "budget": cfg.budget,
                   "card": ", ".join(dict.fromkeys(c for v in st.get("stage_cards", {}).values()
                                                   for c in v.split(", "))) or st["card"],
                   "stage_cards": st.get("stage_cards", {}), "task_ids": list(cfg.tasks), "R": st["R"],
                   "R_task_aware": st["R_task"],
                   "return_task_aware": st.get("return_task", []),
                   "b": st["b"], "stages_done": len(st["R"]), "base_tasks": list(cfg.base_tasks),
                   "base_iterations": cfg.base_iterations, "base_init": cfg.base_init, "library": "library",
                   "routes": st["routes"], "eval_routes": st.get("eval_routes", {}),
                   "entry_of_task": st.get("entry_of_task", {}),
                   "library_actions": st["library_actions"], "wall_s": st["wall_s"],
                   "eval_episodes": cfg.eval_episodes, "eval_seed": cfg.eval_seed}
        uses_library = self.init_rule == "retrieved" or self.routing == "semantic"
        if uses_library and (self.out / "library" / INDEX).is_file():  # the report's map of c_i and q_j
            summary["descriptors"] = {e.id: _rounded(e.centroid) for e in self.library.entries()}
            texts = st.get("query_texts", {})
            tasks = [t for t in cfg.tasks if t in texts]
            if tasks:  # one batch of the recorded texts: no describer (VLM) call here
                summary["queries"] = dict(zip(tasks, map(_rounded, self.embedder.embed([texts[t] for t in tasks]))))
        if cfg.method == "multitask" and st["R"]:
            m = metrics.compute_metrics(R, b, protocol="final")
            summary.update(protocol="final", final_sr=m["final_sr"], fwt=m["fwt"], bwt=m["bwt"], growth=m["growth"])
        elif len(st["R"]) == len(cfg.tasks) and len(cfg.tasks) >= 2:
            m = metrics.compute_metrics(R, b)
            summary.update(final_sr=m["final_sr"], fwt=m["fwt"], bwt=m["bwt"], growth=m["growth"])
            Rt = np.array(st["R_task"], dtype=float)
            summary["bwt_task_aware"] = metrics.bwt(Rt)
            summary["final_sr_task_aware"] = metrics.final_sr(Rt)
        elif 2 <= len(st["R"]) < len(cfg.tasks):
            k = len(st["R"])
            summary["prefix"] = {**metrics.prefix_metrics(R, b),
                                 "bwt_task_aware": metrics.bwt(np.array(st["R_task"], dtype=float)[:, :k])}
        write_json(self.out / "summary.json", summary)
        return summary


def _rounded(v) -> list[float]:
    """An embedding as 6-decimal floats for summary.json (plenty for the report's 2-D map)."""
    return [round(float(x), 6) for x in np.asarray(v).ravel()]


def format_table(summary: dict) -> str:
    """The metrics table printed at the end of a stream."""
    lines = [f"stream {summary['stream']} | method {summary['method']} | seed {summary['seed']} | budget "
             f"{summary['budget']} it/task | {summary['card']}", ""]
    tasks = summary["task_ids"]
    w = max(len(t) for t in tasks)
    lines.append(f"{'stage / task':{w}s} " + " ".join(f"{j:>5d}" for j in range(len(tasks))))
    if summary.get("b"):
        lines.append(f"{'b (zero-shot)':{w}s} " + " ".join(f"{100 * v:5.1f}" for v in summary["b"]))
    joint = summary.get("protocol") == "final"  # multitask: one row, the jointly trained policy
    for i, row in enumerate(summary["R"]):
        lines.append(f"{'joint policy' if joint else tasks[i]:{w}s} " + " ".join(f"{100 * v:5.1f}" for v in row))
    if "final_sr" in summary:
        def pct(key):
            return "n/a" if summary.get(key) is None else f"{100 * summary[key]:+.1f}%"

        lines += ["", f"Final SR {100 * summary['final_sr']:.1f}%   FWT {pct('fwt')}   BWT {pct('bwt')}"
                  + ("   (one jointly trained policy: no stage order, so no FWT or BWT)" if joint
                     else f"   (task-aware BWT {pct('bwt_task_aware')})")]
    if "prefix" in summary:
        p = summary["prefix"]
        lines += ["", f"unfinished: over its first {p['tasks']} tasks, Final SR {100 * p['final_sr']:.1f}%   FWT "
                  f"{100 * p['fwt']:+.1f}%   BWT {100 * p['bwt']:+.1f}%   "
                  f"(task-aware BWT {100 * p['bwt_task_aware']:+.1f}%)"]
    last = summary.get("eval_routes", {}).get(str(len(summary["R"]) - 1))
    if last and any(last):
        own = summary.get("entry_of_task", {})
        hits = sum(e is not None and e == own.get(t) for t, e in zip(tasks, last))
        lines.append(f"last row's routing: {hits} of {len(tasks)} tasks to their own skill's library entry")
    return "\n".join(lines)
