"""`conquer train / eval / export`: MAPPO runs over Newton push envs, held-out evaluation, merged-policy export.

A run directory holds `config.json`, TensorBoard events (rsl-rl's losses plus one curve per reward term and SR),
rsl-rl checkpoints `model_<it>.pt`, `backbone.safetensors` (theta the run used or trained), `skill.safetensors`
and `summary.json` (task, card, iterations, env_steps, env_steps_per_s with collection and update halves, the SR
of every evaluation, final_sr, wall_s). The simulator is reached only through `conquer_sim`'s public API, imported
lazily so that `conquer --help` stays instant.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .mappo import ConquerRunner, MappoConfig, comparable_mappo, train_cfg
from .modules.sag import TRAIN_MODES, SAGActor
from .skills import backbone_hash, load_backbone, load_skill, read_artifact, save_backbone, save_skill, SKILL_FORMAT

BASE_MIX = ("1d-cube-flat", "2d-cuboid-flat", "3d-cuboid-flat")
"""Default task mix for base training of theta: flat tasks with 1, 2 and 3 robots (the paper does not say how
theta was trained; its zero-shot column implies a multi-robot mix)."""
NCCL_SAFE_ENV = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1", "NVSHMEM_DISABLE_NVLS": "1"}


@dataclass
class TrainConfig:
    tasks: tuple[str, ...]
    """Task ids; several make a multi-task batch (base training)."""
    mode: str = "base"
    num_envs: int | None = None
    """Worlds per task (default: the task's own count)."""
    iterations: int = 500
    seed: int = 0
    device: str = "cpu"
    backbone: str | None = None
    """Backbone file (required unless mode is 'base')."""
    init_skill: str | None = None
    """Skill file to initialise the adapter from (transfer)."""
    eval_every: int = 0
    """Iterations between held-out evaluations (0: only at the end)."""
    eval_episodes: int = 128
    """Held-out episodes per evaluation (0: no evaluation, e.g. when a stream evaluates the skill itself)."""
    eval_seed: int = 10_000
    eval_initial: bool = False
    """Also evaluate the policy before the first iteration (the untrained / transferred starting point)."""
    init_std: float | None = None
    """Action std (of each joint target, before the 0.25 action scale) the policy starts from, set after the backbone
    and `init_skill` are loaded (None: keep theirs). A transfer inherits the retrieved skill's std, which shrinks
    from stage to stage (stop 42's GPU stream: 0.17 at its first stage, 0.07 at its fifth); a larger one re-opens
    exploration."""
    mappo: MappoConfig = field(default_factory=MappoConfig)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["tasks"] = list(self.tasks)
        return d


# --------------------------------------------------------------------------------------------------------------
def card_name(device: str) -> str:
    if str(device).startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    return f"cpu ({os.cpu_count()} cores)"


def use_tf32(device: str) -> None:
    """On CUDA, TF32 tensor-core GEMMs for the networks (the precision JAX, and so MuJoCo Playground, uses by
    default on GPUs); full-FP32 GEMMs were 15% of the update's GPU time on an H100
    (benchmarks/results/learn_profile_h100_r3.txt)."""
    if str(device).startswith("cuda"):
        torch.backends.cuda.matmul.allow_tf32 = True


def write_json(path: Path, data) -> None:
    """Write `data` as JSON through a temporary file and a rename (readers never see half a file)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json_text(data) + "\n")
    os.replace(tmp, path)


def json_text(obj, level: int = 0) -> str:
    """JSON indented by two spaces per level, except that a list of numbers (a row of R, an embedding) stays on one
    line, so a 14-task summary reads as a matrix instead of ~10k lines of one float each; so does a list of other
    scalars (a row of entry ids) that fits in 160 characters."""
    pad, end = "  " * (level + 1), "\n" + "  " * level
    if isinstance(obj, dict) and obj:
        items = (f"{pad}{json.dumps(str(k))}: {json_text(v, level + 1)}" for k, v in obj.items())
        return "{\n" + ",\n".join(items) + end + "}"
    if isinstance(obj, (list, tuple)) and obj and not _one_line(obj):
        return "[\n" + ",\n".join(pad + json_text(v, level + 1) for v in obj) + end + "]"
    return json.dumps(obj)


def _one_line(items) -> bool:
    if all(v is None or isinstance(v, (int, float)) for v in items):
        return True
    return all(v is None or isinstance(v, (str, bool, int, float)) for v in items) and len(json.dumps(items)) <= 160


def _checkpoints(out: Path) -> list[Path]:
    """rsl-rl checkpoints `model_<it>.pt` of a run directory, oldest first."""
    found = [(int(m.group(1)), p) for p in out.glob("model_*.pt") if (m := re.fullmatch(r"model_(\d+)\.pt", p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(out: Path) -> Path | None:
    found = _checkpoints(out)
    return found[-1] if found else None


def _distributed() -> tuple[int, int, int]:
    """(world_size, rank, local_rank) from torchrun's environment."""
    return int(os.getenv("WORLD_SIZE", "1")), int(os.getenv("RANK", "0")), int(os.getenv("LOCAL_RANK", "0"))


def make_vec_env(tasks, num_envs: int | None, device: str, seed: int):
    """The rsl-rl view: one task compact, several tasks padded to the largest team."""
    from conquer_sim.env import PushEnv
    from conquer_sim.rsl import MultiTaskVecEnv, RslPushEnv
    from conquer_sim.tasks import get_task

    # NaN actions are counted on the device and raised once per iteration by ConquerRunner (no sync per step)
    envs = [PushEnv(get_task(t), num_envs=num_envs, device=device, seed=seed + 7919 * k, check_actions="deferred")
            for k, t in enumerate(tasks)]
    if len({e.embodiment.name for e in envs}) != 1:
        raise ValueError(f"tasks {list(tasks)} mix embodiments; train one embodiment per backbone")
    return (RslPushEnv(envs[0]) if len(envs) == 1 else MultiTaskVecEnv(envs)), envs


# --------------------------------------------------------------------------------------------------------------
def train(cfg: TrainConfig, out_dir, resume: bool = False, log=print, regularizer=None,
          compile: bool | None = None, copy_backbone: bool = True, init_optimizer: str | None = None) -> dict:
    """Run MAPPO for `cfg`, writing the run directory; returns the summary. `regularizer` (e.g. the EWC penalty)
    gets `install(runner)` before training. `compile` (default: on CUDA) runs the actor and critic networks through
    `torch.compile`, forward and backward: their ~10^3 small kernels per minibatch are launch-bound on a GPU. It is
    a speed setting, not part of the run's config (a run may resume with it changed). `copy_backbone=False` leaves
    the frozen `cfg.backbone` out of the run directory (a stream's stages share the stream's own copy).
    `init_optimizer` (an rsl-rl checkpoint of the same networks) starts Adam's moments and the adaptive learning rate
    from that run's, so one policy passed through several runs keeps one optimizer (the `multitask` rounds)."""
    if cfg.mode not in TRAIN_MODES:
        raise ValueError(f"--mode {cfg.mode!r}: use one of {TRAIN_MODES}")
    if cfg.mode != "base" and not cfg.backbone:
        raise ValueError(f"--mode {cfg.mode} trains on a frozen backbone: pass --backbone FILE "
                         "(make one with `conquer train --mode base`)")
    world, rank, local_rank = _distributed()
    device = cfg.device
    if world > 1 and str(device).startswith("cuda"):  # NCCL, one GPU per process; on CPU the ranks use gloo
        for k, v in NCCL_SAFE_ENV.items():
            os.environ.setdefault(k, v)
        device = f"cuda:{local_rank}"
    out = Path(out_dir)
    cfg_json = cfg.to_json()
    if rank == 0:
        _prepare_out(out, cfg_json, resume)
    if resume and world == 1 and (done := _finished_summary(out, cfg)) is not None:
        log(f"{out} already finished its {done['iterations']} iterations; nothing to resume")
        return done  # no envs are built (building and compiling them is the slow start of a GPU call)

    torch.manual_seed(cfg.seed + rank)
    use_tf32(device)
    t_build = time.perf_counter()
    view, envs = make_vec_env(cfg.tasks, cfg.num_envs, device, cfg.seed + 100_003 * rank)
    envs_s = time.perf_counter() - t_build
    emb = envs[0].embodiment.name
    runner = ConquerRunner(view, train_cfg(emb, view.layout, cfg.mode, cfg.mappo), log_dir=str(out) if rank == 0
                           else None, device=device)
    actor, critic = runner.actor, runner.critic
    if cfg.backbone:
        load_backbone(cfg.backbone, actor, critic)
    if cfg.init_skill:
        load_skill(cfg.init_skill, actor, critic)
    if cfg.init_std is not None:  # a checkpoint loaded below (resume) restores the trained std
        with torch.no_grad():
            actor.distribution.std_param.fill_(cfg.init_std)
    parent = backbone_hash(actor)
    compile = str(device).startswith("cuda") if compile is None else compile
    if compile:
        rows = cfg.mappo.num_steps_per_env * view.num_envs // cfg.mappo.num_mini_batches
        compile = compile_networks(actor, critic, view.get_observations(), rows, log)
    if regularizer is not None:
        regularizer.install(runner)
    log(f"[train] {sum(e.num_envs for e in envs)} worlds of {len(envs)} task(s) built in {envs_s:.1f} s, ready to "
        f"train in {time.perf_counter() - t_build:.1f} s")  # the start-up cost of every (GPU) call
    timing = {"collect_s": 0.0, "learn_s": 0.0}
    _time_iterations(runner, timing)
    eval_envs = EvalEnvs(device)

    summary = _load_summary(out) if resume else None
    ckpt = latest_checkpoint(out) if resume else None
    if ckpt is not None:  # its optimizer state supersedes `init_optimizer`
        runner.load(str(ckpt))
        runner.current_learning_iteration += 1
        log(f"resuming {out} from {ckpt.name} (iteration {runner.current_learning_iteration})")
    elif init_optimizer:
        runner.load(init_optimizer, load_cfg={"optimizer": True})
    summary = summary or {"tasks": list(cfg.tasks), "task": "+".join(cfg.tasks),
                          "mode": cfg.mode, "seed": cfg.seed, "card": card_name(device), "gpus": world,
                          "num_worlds": sum(e.num_envs for e in envs) * world, "evaluations": [],
                          "iterations": 0, "env_steps": 0, "train_s": 0.0, "collect_s": 0.0, "learn_s": 0.0,
                          "wall_s": 0.0}
    t_start = time.perf_counter()
    wall_before = summary["wall_s"]
    card = card_name(device)
    last = summary.get("cards", [{}])[-1]
    if (last.get("card"), last.get("compiled", False)) != (card, compile):  # a resumed run may change card or speed
        summary.setdefault("cards", []).append({"from_iteration": runner.current_learning_iteration, "card": card,
                                                "compiled": compile})
    if rank == 0 and cfg.eval_initial and not summary["evaluations"]:
        ev = {"iteration": 0, "env_steps": 0}
        ev.update(evaluate_actor(actor, cfg.tasks, cfg.eval_episodes, device, cfg.eval_seed, eval_envs))
        summary["evaluations"].append(ev)
        log(f"[eval] iteration 0: SR {_fmt_sr(ev)}")
    worlds = sum(e.num_envs for e in envs) * world
    if (uncounted := runner.current_learning_iteration - summary["iterations"]) > 0:
        # the checkpoint is newer than the summary: rsl-rl also saves at the first iteration of a chunk (`it %
        # save_interval == 0`), so a run killed later in that chunk trained iterations no chunk has counted yet
        summary["iterations"] += uncounted
        summary["env_steps"] += uncounted * cfg.mappo.num_steps_per_env * worlds
    chunk = cfg.eval_every or cfg.iterations
    while runner.current_learning_iteration < cfg.iterations:
        start_it = runner.current_learning_iteration
        n = min(chunk, cfg.iterations - start_it)
        t0 = time.perf_counter()
        stopped = None
        try:
            with _stop_on_sigterm(runner):
                runner.learn(n)
        except StopRequested as stop:  # the chunk ends early, its iterations done so far are kept as any chunk's
            stopped, n = stop, stop.iteration + 1 - start_it
        if str(device).startswith("cuda"):
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
        runner.current_learning_iteration = start_it + n
        summary["iterations"] = start_it + n
        summary["env_steps"] += n * cfg.mappo.num_steps_per_env * worlds
        summary["train_s"] += dt
        summary["collect_s"] += timing["collect_s"]
        summary["learn_s"] += timing["learn_s"]
        summary.setdefault("chunks", []).append({
            "iterations": [start_it, start_it + n], "card": card, "env_steps_per_s": n * cfg.mappo.num_steps_per_env
            * worlds / dt, "collect_s": timing["collect_s"], "learn_s": timing["learn_s"],
            "cuda_graph": runner.alg.cuda_graph})
        timing.update(collect_s=0.0, learn_s=0.0)
        if rank == 0:
            if cfg.eval_episodes > 0 and stopped is None:
                ev = {"iteration": summary["iterations"], "env_steps": summary["env_steps"]}
                ev.update(evaluate_actor(actor, cfg.tasks, cfg.eval_episodes, device, cfg.eval_seed, eval_envs))
                summary["evaluations"].append(ev)
                log(f"[eval] iteration {ev['iteration']}: SR {_fmt_sr(ev)}")
            _finish_summary(summary, wall_before + time.perf_counter() - t_start)
            _save_outputs(out, cfg, actor, critic, parent, summary, copy_backbone)
            _prune_checkpoints(out, keep=2)
        if stopped is not None:
            log(f"{stopped}: checkpoint and outputs saved, rerun with --resume to continue")
            raise stopped
    if rank == 0 and cfg.iterations == 0:  # no training: the outputs are the initial policy (e.g. a shipped theta)
        _finish_summary(summary, wall_before + time.perf_counter() - t_start)
        _save_outputs(out, cfg, actor, critic, parent, summary, copy_backbone)
    elif rank == 0 and not summary["evaluations"] and cfg.eval_episodes > 0:  # resumed after the last iteration
        _finish_summary(summary, summary["wall_s"])
    _leave_process_group(world)
    return summary


def _leave_process_group(world: int) -> None:
    """The ranks end together: rank 0 evaluates and saves after the last chunk while the others are done, and a gloo
    rank that exits with its process group alive can abort ("terminate called without an active exception",
    SIGABRT; 3 of 24 runs of the gloo scaling test and one CI clone at stop 55), which torchrun reports as a failed
    run."""
    if world > 1 and torch.distributed.is_initialized():
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()


def config_changes(old: dict, now: dict, keys=None) -> dict:
    """{key: (old value, new value)} of the keys (default: every key of `now`) whose values differ."""
    return {k: (old.get(k), now.get(k)) for k in (now if keys is None else keys) if old.get(k) != now.get(k)}


def describe_changes(changed: dict) -> str:
    """`config_changes` as the refusals word it: 'key was OLD, now NEW, ...'."""
    return ", ".join(f"{k} was {a!r}, now {b!r}" for k, (a, b) in changed.items())


def _prepare_out(out: Path, cfg_json: dict, resume: bool) -> None:
    cfg_path = out / "config.json"
    if resume:
        if not cfg_path.is_file():
            raise FileNotFoundError(f"--resume: {out} has no config.json (nothing to resume)")
        old = json.loads(cfg_path.read_text())
        old["mappo"] = comparable_mappo(old.get("mappo"))
        now = {**cfg_json, "mappo": comparable_mappo(cfg_json["mappo"])}
        changed = config_changes(old, now)
        changed.pop("iterations", None)  # a resumed run may train on for more iterations
        if changed:
            raise ValueError(f"--resume: the config differs from the run in {out}: " + describe_changes(changed))
    elif out.exists() and any(out.glob("model_*.pt")):
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    write_json(cfg_path, cfg_json)


def _prune_checkpoints(out: Path, keep: int) -> None:
    """Keep the newest `keep` rsl-rl checkpoints (each holds the optimizer state, so runs stay resumable)."""
    for p in _checkpoints(out)[:-keep]:
        p.unlink()


def _load_summary(out: Path) -> dict | None:
    p = out / "summary.json"
    return json.loads(p.read_text()) if p.is_file() else None


def _finished_summary(out: Path, cfg: TrainConfig) -> dict | None:
    """The summary of a run in `out` that has nothing left to do for `cfg` (all iterations trained, its outputs
    written and, if `cfg` evaluates, the last evaluation made after the last iteration), else None."""
    summary = _load_summary(out)
    if summary is None or summary["iterations"] < cfg.iterations or not (out / "skill.safetensors").is_file():
        return None
    if cfg.mode == "base" and not (out / "backbone.safetensors").is_file():
        return None
    evs = summary["evaluations"]
    if cfg.eval_episodes > 0 and not (evs and evs[-1]["iteration"] >= summary["iterations"]):
        return None
    return summary


def compile_networks(actor, critic, obs, minibatch_rows: int | None = None, log=print) -> bool:
    """`torch.compile` the actor's and critic's networks in place (state-dict keys unchanged), checked by a
    no-grad forward on `obs` (the rollout's batch) and a forward and backward on `minibatch_rows` rows (the update's
    batch; a second shape is where torch switches to a dynamic-shape graph, so both graphs are built and checked
    here). If the compiler is unusable on this machine, both networks stay eager (warned)."""
    actor.mlp.compile()
    critic.mlp.compile()
    rows = minibatch_rows or obs.batch_size[0]
    batch = obs[torch.arange(rows, device=obs.device) % obs.batch_size[0]]
    try:
        with torch.no_grad():
            actor(obs), critic(obs)
        (actor(batch).sum() + critic(batch).sum()).backward()
        return True
    except Exception as err:  # noqa: BLE001 - any compiler failure (no Triton, no C compiler, ...)
        log(f"warning: torch.compile unusable here ({type(err).__name__}: {str(err)[:200]}); training eager")
        for net in (actor.mlp, critic.mlp):
            net._compiled_call_impl = None
        return False
    finally:
        actor.zero_grad(set_to_none=True)
        critic.zero_grad(set_to_none=True)


class StopRequested(SystemExit):
    """SIGTERM reached training (`timeout`, a scheduler, the device tool's call limit): raised once the iteration
    in flight is finished and checkpointed, and the process exits with status 143 as a default-handled SIGTERM
    would, having lost no finished iteration (a kill lost every iteration since the last save interval)."""

    def __init__(self, iteration: int):
        super().__init__(143)
        self.iteration = iteration

    def __str__(self) -> str:
        return f"stopped by SIGTERM after iteration {self.iteration}"


@contextlib.contextmanager
def _stop_on_sigterm(runner: ConquerRunner):
    """While `runner.learn` runs: a SIGTERM ends training after the current iteration with a checkpoint
    `model_<it>.pt` (rank 0) and `StopRequested`. Signal handlers can only be set in the main thread; elsewhere
    SIGTERM keeps its handler."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    requested = []
    previous = signal.signal(signal.SIGTERM, lambda *_: requested.append(True))
    log = runner.logger.log

    def log_then_stop(**kw):
        result = log(**kw)
        if requested:
            if runner.logger.writer is not None:
                runner.save(os.path.join(runner.logger.log_dir, f"model_{kw['it']}.pt"))
                runner.logger.writer.flush()
            raise StopRequested(kw["it"])
        return result

    runner.logger.log = log_then_stop
    try:
        yield
    finally:
        runner.logger.log = log
        signal.signal(signal.SIGTERM, previous)


def _time_iterations(runner: ConquerRunner, timing: dict) -> None:
    """Accumulate rsl-rl's per-iteration collection and update times (its logger receives both)."""
    original = runner.logger.log

    def log(**kw):
        timing["collect_s"] += kw["collect_time"]
        timing["learn_s"] += kw["learn_time"]
        return original(**kw)

    runner.logger.log = log


def _finish_summary(summary: dict, wall_s: float) -> None:
    """Derived fields: wall time (s, all calls, evaluations included), throughput, SR curve, final SR, and `card`
    naming every card the run used with its iterations (a resumed run may move between cards)."""
    summary["wall_s"] = wall_s
    spans: list[list] = []  # [card, first iteration]
    for entry in summary.get("cards", []):
        if not spans or spans[-1][0] != entry["card"]:
            spans.append([entry["card"], entry["from_iteration"]])
    if len(spans) > 1:
        ends = [start - 1 for _, start in spans[1:]] + [summary["iterations"]]
        summary["card"] = ", ".join(f"{c} (iterations {a}-{b})" for (c, a), b in zip(spans, ends))
    elif spans:
        summary["card"] = spans[0][0]
    t = summary["train_s"]
    summary["env_steps_per_s"] = summary["env_steps"] / t if t else 0.0
    busy = summary["collect_s"] + summary["learn_s"]
    summary["collect_share"] = summary["collect_s"] / busy if busy else 0.0
    evs = summary["evaluations"]
    summary["sr_curve"] = [[e["iteration"], e["sr"]] for e in evs]
    summary["final_sr"] = evs[-1]["sr"] if evs else None


def _save_outputs(out: Path, cfg: TrainConfig, actor, critic, parent: str, summary: dict,
                  copy_backbone: bool = True) -> None:
    info = {"tasks": list(cfg.tasks), "iterations": summary["iterations"], "env_steps": summary["env_steps"],
            "final_sr": summary["final_sr"], "seed": cfg.seed, "init_skill": cfg.init_skill}
    if cfg.mode == "base":
        h = save_backbone(out / "backbone.safetensors", actor, critic, info)
    else:
        h = parent
        if copy_backbone and Path(cfg.backbone).resolve() != (out / "backbone.safetensors").resolve():
            shutil.copyfile(cfg.backbone, out / "backbone.safetensors")
    save_skill(out / "skill.safetensors", actor, critic, backbone=h, info=info)
    summary["backbone_hash"] = h
    write_json(out / "summary.json", summary)


def _fmt_sr(ev: dict) -> str:
    return ", ".join(f"{t} {r['sr']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]" for t, r in ev["per_task"].items())


# --------------------------------------------------------------------------------------------------------------
def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


class EvalEnvs:
    """Evaluation envs kept for reuse: one per (task, episodes), built at its first evaluation and `reseed`ed for
    every later one, which then starts exactly as a freshly built env would (tests/test_train.py checks an
    evaluation in a reused env against one in a fresh env, bit for bit on CPU). A stream evaluates each task many
    times (row after row of R); a fresh env cost each of them a scene build, the solver's initialisation and, on a
    GPU, a CUDA-graph capture. Eager, as fresh evaluation envs were (whether compiling a reused env's torch work
    pays back over a stream's evaluations of a task is not measured yet)."""

    def __init__(self, device: str):
        self.device = device
        self._envs: dict[tuple[str, int], object] = {}
        self.build_s = 0.0
        """Seconds the last `start` spent building its env (0 for a reused one)."""

    def start(self, task: str, episodes: int, seed: int):
        """(env, first observations) of an evaluation: the reused env reseeded, or a new one."""
        from conquer_sim.env import PushEnv

        env, t0 = self._envs.get((task, episodes)), time.perf_counter()
        if env is None:
            env = self._envs[(task, episodes)] = PushEnv(task, num_envs=episodes, device=self.device, seed=seed,
                                                         compile=False)
            self.build_s = time.perf_counter() - t0
        else:
            env.reseed(seed)
            self.build_s = 0.0
        return env, env.reset()


@torch.inference_mode()
def run_episodes(policy, task, episodes: int, device: str, seed: int, facts: bool = False,
                 envs: EvalEnvs | None = None, host_draws: bool = False) -> dict:
    """One episode in each of `episodes` parallel worlds with the deterministic `policy` ((B, D) -> (B, A) means,
    compact layout), starting from the states drawn with `seed`; returns successes, SR, its 95% interval and the
    mean episode return, plus per-episode motion facts (object displacement m, yaw change rad, final distance to the
    target m, largest tilt rad, duration s, success) when `facts`. `envs` reuses its env for the task (a fresh env
    is built and dropped otherwise); the result is the same either way. `host_draws` (fresh envs only) draws the
    episodes on the CPU generator, so a CUDA evaluation starts from the CPU's episodes of `seed` (`PushEnv`)."""
    from conquer_sim.env import PushEnv
    from conquer_sim.mdp.math import yaw_of

    # Every evaluation starts from the same state whatever ran before (R_Ti = R_ii must hold exactly): a fresh env,
    # or a reused one reseeded. A reused env drifted until stop 2 found the cause: the first observation after a
    # reset carried the previous episode's contacts (fixed in PushEnv: `contact_stale`).
    if envs is None:
        env = PushEnv(task, num_envs=episodes, device=device, seed=seed, compile=False, host_draws=host_draws)
        obs = env.reset()
    elif host_draws:
        raise ValueError("host_draws needs a fresh env (envs=None): EvalEnvs' reused envs draw on the device")
    else:
        env, obs = envs.start(task, episodes, seed)
    E, n = env.num_envs, env.num_robots
    finished = torch.zeros(E, dtype=torch.bool, device=env.device)
    success = torch.zeros_like(finished)
    ret = torch.zeros(E, device=env.device)
    obj = env.body_q[env.object_ids]
    start_xy, start_yaw = obj[:, :2].clone(), yaw_of(obj[:, 3:7])
    last_xy, last_yaw, last_dist = start_xy.clone(), start_yaw.clone(), torch.zeros(E, device=env.device)
    tilt = torch.zeros(E, device=env.device)
    steps = torch.zeros(E, device=env.device)
    for step in range(env.max_episode_steps + 1):
        obj = env.body_q[env.object_ids]
        live = ~finished
        last_xy = torch.where(live[:, None], obj[:, :2], last_xy)
        last_yaw = torch.where(live, yaw_of(obj[:, 3:7]), last_yaw)
        last_dist = torch.where(live, (obj[:, :2] - env.target_pos[:, :2]).norm(dim=-1), last_dist)
        up_z = 1 - 2 * (obj[:, 3] ** 2 + obj[:, 4] ** 2)  # z of the object's up axis (xyzw quaternion)
        tilt = torch.where(live, torch.maximum(tilt, torch.arccos(up_z.clamp(-1, 1))), tilt)
        actions = policy(obs["policy"].reshape(E * n, -1)).reshape(E, n, -1)
        obs, rew, _, _, info = env.step(actions)
        ret += torch.where(finished, 0.0, rew.mean(dim=1))
        steps += live.float()
        done = info["episode_done"] & ~finished
        success |= info["episode_success"] & done
        finished |= done
        if step % 50 == 49 and bool(finished.all()):
            break
    if envs is None:
        env.close()
    k = int(success.sum())
    lo, hi = wilson_interval(k, E)
    out = {"sr": k / E, "successes": k, "episodes": E, "ci95": [lo, hi], "mean_return": float(ret.mean())}
    if facts:
        dyaw = torch.atan2(torch.sin(last_yaw - start_yaw), torch.cos(last_yaw - start_yaw))
        out["facts"] = [{"displacement": float(d), "heading_change": float(h), "final_distance": float(f),
                         "success": bool(sc), "tilt": float(t), "duration_s": float(st) * env.dt,
                         "episode_return": float(r)}
                        for d, h, f, sc, t, st, r in zip((last_xy - start_xy).norm(dim=-1), dyaw, last_dist, success,
                                                         tilt, steps, ret)]
    return out


def evaluate_actor(actor: SAGActor, tasks, episodes: int, device: str, seed: int,
                   envs: EvalEnvs | None = None) -> dict:
    """Held-out SR of the actor's deterministic policy on each task (its weights are used as they are)."""
    net = _compact_twin(actor).to(device).eval()
    per_task = {t: run_episodes(net, t, episodes, device, seed, envs=envs) for t in tasks}
    return {"sr": sum(r["sr"] for r in per_task.values()) / len(per_task), "per_task": per_task}


def _compact_twin(actor: SAGActor) -> torch.nn.Module:
    """A copy of the actor's net that reads the compact layout (weights do not depend on the layout)."""
    import copy

    net = copy.deepcopy(actor.mlp)
    net.backbone.ally_slots = -1
    return net


# --------------------------------------------------------------------------------------------------------------
def build_actor(task: str, device: str = "cpu", mode: str = "adapter") -> SAGActor:
    """A compact-layout SAG actor for `task` (no env needed: the layout comes from the embodiment)."""
    from tensordict import TensorDict

    from conquer_sim.embodiment import get_embodiment
    from conquer_sim.tasks import get_task

    spec = get_task(task)
    emb = get_embodiment(spec.embodiment)
    obs = TensorDict({"policy": torch.zeros(1, emb.obs_dim(spec.num_robots))}, batch_size=[1])
    return SAGActor(obs, {"actor": ["policy"]}, "actor", emb.action_dim, embodiment=emb.name, mode=mode,
                    distribution_cfg={"class_name": "GaussianDistribution", "std_type": "scalar"}).to(device)


def load_policy(skill: str, task: str, backbone: str | None = None, device: str = "cpu") -> SAGActor:
    """Backbone + skill as an actor for `task`; the backbone defaults to `backbone.safetensors` beside the skill."""
    backbone = backbone or str(Path(skill).with_name("backbone.safetensors"))
    _, meta = read_artifact(skill, SKILL_FORMAT)
    actor = build_actor(task, "cpu", mode=meta.get("mode", "adapter"))
    load_backbone(backbone, actor)
    load_skill(skill, actor)
    return actor.to(device).eval()


def evaluate_skill(skill: str, task: str, episodes: int = 128, device: str = "cpu", seed: int = 10_000,
                   backbone: str | None = None, facts: bool = False, envs: EvalEnvs | None = None,
                   host_draws: bool = False) -> dict:
    """`run_episodes` of a skill file's deterministic policy (backbone + skill merged)."""
    actor = load_policy(skill, task, backbone, device)
    return run_episodes(actor.merged_net().to(device), task, episodes, device, seed, facts=facts, envs=envs,
                        host_draws=host_draws)


def export_skill(skill: str, task: str, out_dir, backbone: str | None = None) -> dict:
    """Write TorchScript `policy.pt` and ONNX `policy.onnx` of the merged policy for `task`'s team size; returns
    paths and the max |difference| of each export against the torch policy on 64 random observations (a fixed
    draw: with the global generator's, the ONNX difference ranged over 2e-6..2.7e-4 with what ran before)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    actor = load_policy(skill, task, backbone, "cpu")
    net = actor.merged_net()
    dim = actor.obs_dim
    example = torch.randn(64, dim, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = actor.mlp(example)
    scripted = torch.jit.script(net)
    jit_path = out / "policy.pt"
    scripted.save(str(jit_path))
    onnx_path = out / "policy.onnx"
    # export a fresh merged copy (exporting the scripted `net` named its input "x"); batch 2: size-1 dims specialise
    torch.onnx.export(actor.merged_net(), (example[:2],), str(onnx_path), input_names=["obs"],
                      output_names=["actions"], dynamic_shapes={"x": {0: torch.export.Dim("batch", min=1)}},
                      dynamo=True,
                      external_data=False)
    with torch.no_grad():
        jit_diff = float((torch.jit.load(str(jit_path))(example) - ref).abs().max())
    result = {"torchscript": str(jit_path), "onnx": str(onnx_path), "obs_dim": dim, "jit_max_abs_diff": jit_diff}
    try:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
        result["onnx_max_abs_diff"] = float(abs(sess.run(None, {"obs": example.numpy()})[0] - ref.numpy()).max())
    except ImportError:
        result["onnx_max_abs_diff"] = None
    return result
