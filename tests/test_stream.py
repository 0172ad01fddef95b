"""`conquer stream` on a short point-robot stream (CPU): the matrix and metrics, bit-identical old adapters,
R_Ti = R_ii under task-aware routing, a measured fine-tune baseline, refusal of a changed config, and a kill -9
mid-stage whose resumed run ends with the same library as an uninterrupted one."""

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import load_benchmark

from conquer_rl.continual import metrics
from conquer_rl.continual.stream import (Stream, StreamConfig, format_table, iteration_seconds_guess, stream_eta,
                                        stream_eta_by_task)
from conquer_rl.library import SkillLibrary
from conquer_rl.mappo import MappoConfig
from conquer_rl.skills import SKILL_FORMAT, read_artifact
from conquer_rl.train import latest_checkpoint

# 2 s episodes (the point-mini tasks' 8 s otherwise): evaluations are most of these streams' time on 2 cores
TASKS = ("1d-cube-flat-point-mini-2s", "2d-cuboid-flat-point-mini-2s")
ARGS = ["--stream", ",".join(TASKS), "--budget", "2", "--base-iterations", "2", "--num-envs", "8",
        "--eval-episodes", "4", "--rollout", "8", "--seed", "3"]


def config(method="conquer", budget=2):
    """The in-process twin of `ARGS` (the CLI's point defaults: 24-step rollouts overridden to 8, lr 1e-3)."""
    return StreamConfig(stream=",".join(TASKS), tasks=TASKS, method=method, budget=budget, base_iterations=2,
                        num_envs=8, eval_episodes=4, seed=3,
                        mappo=MappoConfig(num_steps_per_env=8, learning_rate=1e-3))


def run_cli(out, wait=True):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "conquer_rl.cli", "stream", *ARGS, "--out", str(out)]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, text=True)
    if wait:
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, err[-3000:]
    return p


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("stream") / "full"
    run_cli(out)
    return out


def library_snapshot(path):
    lib = SkillLibrary.open(path)
    return {e.id: (e.task_id, e.centroid.tolist(), {k: v.clone() for k, v in lib.load_tensors(e.id).items()})
            for e in lib.entries()}


def assert_same_library(path_a, path_b):
    """The two libraries hold the same entries: task, centroid (to float tolerance) and tensors (bit for bit)."""
    a, b = library_snapshot(path_a), library_snapshot(path_b)
    assert set(a) == set(b)
    for k in a:
        assert a[k][0] == b[k][0] and np.allclose(a[k][1], b[k][1])
        assert all(torch.equal(a[k][2][n], b[k][2][n]) for n in a[k][2])


def test_matrix_metrics_and_task_aware_exactness(uninterrupted):
    s = json.loads((uninterrupted / "summary.json").read_text())
    R, b = np.array(s["R"]), np.array(s["b"])
    assert R.shape == (2, 2) and b.shape == (2,) and s["task_ids"] == list(TASKS)
    m = metrics.compute_metrics(R, b)
    assert s["final_sr"] == pytest.approx(m["final_sr"]) and s["fwt"] == pytest.approx(m["fwt"])
    assert s["bwt"] == pytest.approx(m["bwt"])
    for key in ("stream", "method", "seed", "budget", "card", "growth"):
        assert key in s
    Rt, rets = np.array(s["R_task_aware"]), s["return_task_aware"]
    # the old skill re-evaluated after the next stage scores exactly what it scored when it was trained
    assert Rt[1, 0] == Rt[0, 0] and rets[1][0] == rets[0][0]
    assert s["bwt_task_aware"] == 0.0


def test_summary_records_the_entry_each_row_routes_to(uninterrupted):
    """`eval_routes` names, per row, the library entry each task's R entry used (an entry of the library), where it
    is an already trained task's own entry the routed SR equals the task-aware SR, and the printed table counts the
    last row's own-entry routes."""
    s = json.loads((uninterrupted / "summary.json").read_text())
    lib = SkillLibrary.open(uninterrupted / "library")
    ids, own = {e.id for e in lib.entries()}, s["entry_of_task"]
    assert len(ids) == 2  # one entry per task (the gate keeps these two apart), so "own" is unambiguous
    assert set(s["eval_routes"]) == {"0", "1"} and set(own) == set(TASKS) and set(own.values()) <= ids
    for i, row in s["eval_routes"].items():
        assert len(row) == len(TASKS) and set(row) <= ids  # conquer routes every task to some entry
        for j, (t, e) in enumerate(zip(TASKS, row)):
            if e == own.get(t) and j <= int(i):
                assert s["R"][int(i)][j] == s["R_task_aware"][int(i)][j]
    hits = sum(e == own[t] for t, e in zip(TASKS, s["eval_routes"]["1"]))
    assert f"last row's routing: {hits} of 2 tasks to their own skill's library entry" in format_table(s)


def test_summary_carries_the_descriptors_and_queries_the_report_maps(uninterrupted, tmp_path):
    """summary.json holds every library centroid c_i and every task's retrieval query q_j, so a report drawn from
    the summary alone (the committed results keep no library) maps both."""
    s = json.loads((uninterrupted / "summary.json").read_text())
    lib = SkillLibrary.open(uninterrupted / "library")
    assert set(s["descriptors"]) == {e.id for e in lib.entries()} and set(s["queries"]) == set(TASKS)
    for e in lib.entries():
        np.testing.assert_allclose(s["descriptors"][e.id], e.centroid, atol=1e-6)
    # q of the second task is the query that retrieved its source: the distance the stream recorded
    route, first = s["routes"][1], lib.entries()[0]
    assert route["source"] == first.id
    q = np.array(s["queries"][TASKS[1]])
    assert q.shape == (lib.dim,) and np.linalg.norm(q - first.centroid) == pytest.approx(route["distance"], abs=1e-5)
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({**s, "library": None}))
    from conquer_rl.continual.report import write_report

    res = write_report([run], tmp_path / "rep")
    assert "skill_map.png" in res["files"]
    note = [n for n in res["notes"] if n.startswith("skill map")][0]
    assert f"{len(s['descriptors'])} descriptors from summary.json, 2 queries" in note


def test_eta_before_a_task_stage_is_the_mean_stage_time_over_every_call():
    """The stream's wall seconds over all its calls per finished stage, times the stages left (a resumed stage's
    earlier seconds count: the GPU stream's ETA after resumed stages used to be about half the real time)."""
    assert stream_eta(3000.0, 6, 9) == 4500.0
    assert stream_eta(40.0, 0, 3) == 120.0  # before any stage finished: the elapsed time per stage


def test_eta_by_task_scales_with_the_robots_simulated_and_terrain():
    """Finished stages' (agents = worlds x robots, terrain, s per iteration) at the paper's world counts: 1-robot
    flat (4096 agents) 0.5, 2-robot flat (8192) 0.8, 1-robot rough (4096) 0.75. Hand-computed guesses: a matching
    stage's mean; a line through (4096, 0.5) and (8192, 0.8) gives 0.65 s for 3 robots in 2048 worlds (6144 agents)
    on flat, less than the 2-robot stages, as on the GPU at stop 48; one agent count on rough scales in proportion
    (8192 agents: 1.5 s); no stage on the terrain: the mean per agent."""
    finished = [(4096, "flat", 0.5), (8192, "flat", 0.8), (4096, "rough", 0.75)]
    assert iteration_seconds_guess(finished, 8192, "flat") == pytest.approx(0.8)
    assert iteration_seconds_guess(finished, 6144, "flat") == pytest.approx(0.65)
    assert iteration_seconds_guess(finished, 8192, "rough") == pytest.approx(1.5)
    assert iteration_seconds_guess(finished, 8192, "stairs") == pytest.approx(2 * (0.5 + 0.4 + 0.75) / 3)
    # 500 iterations of a 3-robot flat stage (2048 worlds) and a 2-robot rough one (4096), 60 s of evaluations each
    assert stream_eta_by_task(finished, [(6144, "flat"), (8192, "rough")], 500, 60.0) == \
        pytest.approx(325 + 750 + 120)


def test_stream_eta_reads_the_finished_stages_training_time(uninterrupted):
    """With the last stage taken out of `done`, the run's ETA is that stage's guess from the first stage's
    `train/summary.json` (1 robot on flat in 8 worlds, so 2 robots in 8 worlds scale in proportion to the robots)
    plus the mean evaluation time."""
    stream = Stream.open(uninterrupted, log=lambda m: None)
    stages = ["base"] + [f"{i:02d}-{t}" for i, t in enumerate(TASKS)]
    stream.state["done"] = stages[:2]
    first = json.loads((uninterrupted / "stages" / stages[1] / "train" / "summary.json").read_text())
    spi = first["train_s"] / first["iterations"]
    expected = 2 * 2 * spi + float(np.mean(stream.state["evaluation_seconds"]))
    assert stream._eta(stages) == pytest.approx(expected)


def test_old_adapters_stay_bit_identical(uninterrupted):
    state = json.loads((uninterrupted / "state.json").read_text())
    lib = SkillLibrary.open(uninterrupted / "library")
    for act in state["library_actions"]:
        if act["action"] != "insert":
            continue
        tensors, _ = read_artifact(uninterrupted / state["skills"][act["task"]], SKILL_FORMAT)
        stored = lib.load_tensors(act["entry"])
        later = [a for a in state["library_actions"] if a["entry"] == act["entry"] and a["action"] == "update"]
        if not later:
            assert set(stored) == set(tensors) and all(torch.equal(stored[k], tensors[k]) for k in tensors)
    first_skill = uninterrupted / state["skills"][TASKS[0]]
    assert read_artifact(first_skill, SKILL_FORMAT)[1]["backbone_hash"] == \
        read_artifact(uninterrupted / state["skills"][TASKS[1]], SKILL_FORMAT)[1]["backbone_hash"]


def test_kill_mid_stage_then_resume_gives_the_same_library(uninterrupted, tmp_path):
    out = tmp_path / "killed"
    p = run_cli(out, wait=False)
    deadline = time.time() + 600
    # killed once stage 01's training has begun (its config is written first): the stage's checkpoint, the marker
    # until stop 47, comes about a second before the stage commits, and a fresh-clone CI once polled past that
    target = out / "stages" / f"01-{TASKS[1]}" / "train" / "config.json"
    while time.time() < deadline and not target.is_file():
        assert p.poll() is None, p.stderr.read()[-3000:]
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    state = json.loads((out / "state.json").read_text())
    assert f"01-{TASKS[1]}" not in state["done"] and "base" in state["done"]
    cut = json.loads((out / "summary.json").read_text())  # written at every finished stage
    assert cut["stages_done"] == 1 and cut["R"] == state["R"] and "final_sr" not in cut
    run_cli(out)  # the same command resumes
    assert_same_library(uninterrupted / "library", out / "library")
    sa = json.loads((uninterrupted / "summary.json").read_text())
    sb = json.loads((out / "summary.json").read_text())
    assert sa["R"] == sb["R"] and sa["R_task_aware"] == sb["R_task_aware"]


def test_a_stage_killed_after_its_first_library_write_is_undone(uninterrupted, tmp_path):
    """The first task stage starts before any library exists; killed after its insert, the re-run stage must start
    from no library again (it used to keep the insert and update it, a second revision of the same skill)."""
    import shutil

    run = tmp_path / "first"
    shutil.copytree(uninterrupted, run, ignore=shutil.ignore_patterns("library"))
    stage = f"00-{TASKS[0]}"
    Stream.open(run)._begin(stage)  # the stage starts with no library ...
    shutil.copytree(uninterrupted / "library", run / "library")  # ... writes one, and is killed before `_commit`
    Stream.open(run)._begin(stage)  # the re-run
    assert not (run / "library").exists()
    s = Stream.open(run)
    s._begin(stage)
    s._commit(stage)  # a finished stage drops its backup
    assert not (run / f"library.before-{stage}").exists()


def test_an_ewc_stage_killed_after_folding_its_fisher_in_is_undone(uninterrupted, tmp_path):
    """`ewc` folds each stage's Fisher into ewc.safetensors before the stage's evaluations; a stage killed after
    that and run again must fold it into the file as the stage found it (the second fold counted the task twice),
    and a first stage that found no file must find none again."""
    import shutil

    run = tmp_path / "ewc"
    shutil.copytree(uninterrupted, run)
    state = json.loads((run / "state.json").read_text())
    state["config"]["method"] = "ewc"
    (run / "state.json").write_text(json.dumps(state))
    ewc, first, second = run / "ewc.safetensors", f"00-{TASKS[0]}", f"01-{TASKS[1]}"
    Stream.open(run)._begin(first)  # no Fisher yet ...
    ewc.write_bytes(b"task 0")  # ... the stage folds its own in and is killed before `_commit`
    Stream.open(run)._begin(first)
    assert not ewc.exists()
    ewc.write_bytes(b"task 0")
    s = Stream.open(run)
    s._commit(first)
    s._begin(second)
    ewc.write_bytes(b"task 0 + task 1")  # killed after the fold
    s = Stream.open(run)
    s._begin(second)  # the re-run
    assert ewc.read_bytes() == b"task 0"
    s._commit(second)  # a finished stage drops its backups
    assert not list(run.glob("ewc.before-*")) and s.cfg.method == "ewc"


def test_changed_config_refuses_to_resume(uninterrupted):
    with pytest.raises(ValueError, match="budget was 2, now 3"):
        Stream(config(budget=3), uninterrupted)


def test_a_run_begun_before_a_speed_only_setting_existed_resumes(uninterrupted, tmp_path):
    """A state.json written before `MappoConfig.cuda_graph` existed (the committed GPU stream's) resumes, and
    switching the graphed update off is no config change; a PPO setting that changes results still refuses."""
    import shutil

    run = tmp_path / "old"
    shutil.copytree(uninterrupted, run)
    state = json.loads((run / "state.json").read_text())
    del state["config"]["mappo"]["cuda_graph"]
    (run / "state.json").write_text(json.dumps(state))
    cfg = Stream.open(run).cfg
    assert cfg.mappo.cuda_graph  # the default
    cfg.mappo = cfg.mappo.replace(cuda_graph=False)
    Stream(cfg, run)
    cfg.mappo = cfg.mappo.replace(clip_param=0.3)
    with pytest.raises(ValueError, match="another config"):
        Stream(cfg, run)


GPU_STREAM = Path(__file__).resolve().parents[1] / "results/gpu/canonical14-conquer-s0"


def runbook_stream_args(name: str) -> str:
    """The runbook's resume command of the GPU stream `name` (docs/gpu_runbook.md), with the `--device cuda` that
    gpu_stream.sh adds."""
    return "stream --device cuda " + re.search(
        rf"`RUNS=\S+ LIMIT=\d+ bash benchmarks/gpu_stream.sh {name} ([^`]+)`",
        (GPU_STREAM.parents[2] / "docs" / "gpu_runbook.md").read_text()).group(1)


GPU_STREAM_ARGS = runbook_stream_args("canonical14-conquer-s0")


def test_the_committed_gpu_stream_resumes_with_its_documented_command(tmp_path):
    """A change to `conquer stream`'s defaults must not turn the committed canonical-14 Go2 stream (hours of GPU) into
    'another config' on the next device call: the documented command resumes it; another budget still refuses."""
    from conquer_rl.cli import build_parser, stream_config

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "state.json").write_bytes((GPU_STREAM / "state.json").read_bytes())
    args = GPU_STREAM_ARGS.split()
    s = Stream(stream_config(build_parser().parse_args(args)), tmp_path / "run", log=lambda *_: None)
    assert s.state == json.loads((GPU_STREAM / "state.json").read_text())  # opened as it is, not begun afresh
    assert s.cfg.base_tasks == ("1d-cube-flat", "2d-cuboid-flat", "3d-cuboid-flat")
    with pytest.raises(ValueError, match="budget was 500, now 400"):
        Stream(stream_config(build_parser().parse_args(args + ["--budget", "400"])), tmp_path / "run")
    with pytest.raises(ValueError, match="stage_init_std was None, now 0.3"):
        Stream(stream_config(build_parser().parse_args(args + ["--stage-init-std", "0.3"])), tmp_path / "run")


def test_the_restarted_gpu_stream_takes_the_committed_base_stage(tmp_path, monkeypatch):
    """The runbook's command for the stream started over with `--stage-init-std 0.3` takes the committed stream's
    base stage (`--base-from`) on its first device call: the base settings agree, so theta is copied and b read from
    the committed memo, with no training and no simulation."""
    import conquer_rl.continual.stream as stream_mod
    from conquer_rl.cli import build_parser, stream_config

    def forbidden(*a, **k):
        raise AssertionError("the restarted stream must take the committed base stage, not train or simulate it")

    monkeypatch.setattr(stream_mod, "train", forbidden)
    monkeypatch.setattr(stream_mod, "evaluate_skill", forbidden)
    args = build_parser().parse_args(runbook_stream_args("canonical14-conquer-std03-s0").split())
    assert args.stage_init_std == 0.3
    s = Stream(stream_config(args), tmp_path / "restarted", log=lambda *_: None,
               base_from=GPU_STREAM.parents[2] / args.base_from)
    s._base_stage()
    assert s.state["b"] == json.loads((GPU_STREAM / "state.json").read_text())["b"]


@pytest.mark.parametrize("name, method, done", [("canonical14-conquer-std03-s0", "conquer", 15),
                                                ("canonical14-finetune-std03-s0", "finetune", 8),
                                                ("canonical14-ewc-lam0.01-std03-s0", "ewc", 5)])
def test_the_restarted_gpu_streams_resume_with_their_documented_commands(tmp_path, name, method, done):
    """The runbook's command for each GPU stream the device calls continue (`conquer`, finished: base and 14 stages;
    its `finetune` and `ewc` baselines, begun) opens its committed state as it is: a changed default would refuse
    the next call as 'another config'."""
    from conquer_rl.cli import build_parser, stream_config

    committed = GPU_STREAM.parent / name / "state.json"
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "state.json").write_bytes(committed.read_bytes())
    args = build_parser().parse_args(runbook_stream_args(name).split())
    assert args.method == method
    s = Stream(stream_config(args), tmp_path / "run", log=lambda *_: None)
    assert s.state == json.loads(committed.read_text()) and len(s.state["done"]) >= done


def test_the_baseline_pair_script_continues_each_run_with_its_documented_command():
    """`benchmarks/gpu_baseline_pair.sh`, the one-line device call of the `finetune`/`ewc` pair, passes each run the
    arguments of the runbook's resume command for it (which the test above opens on the committed state)."""
    from conquer_rl.cli import build_parser

    script = (GPU_STREAM.parents[2] / "benchmarks" / "gpu_baseline_pair.sh").read_text()
    var = dict(re.findall(r'^(SHARED|EWC|FINETUNE)="([^"]+)"$', script, flags=re.M))
    assert set(var) == {"SHARED", "EWC", "FINETUNE"}
    for run in ("EWC", "FINETUNE"):
        name, *own = var[run].split()
        script_args = build_parser().parse_args(["stream", "--device", "cuda", *own, *var["SHARED"].split()])
        assert script_args == build_parser().parse_args(runbook_stream_args(name).split()), run


def test_the_baseline_pair_script_saves_the_kernel_cache_once_after_both_runs(tmp_path):
    """With KCACHE=save, `gpu_baseline_pair.sh` saves the machine's kernel cache once, after both runs have ended,
    and neither run saves it itself (two saves would write the same $OUT/kcache.* at once)."""
    script = GPU_STREAM.parents[2] / "benchmarks" / "gpu_baseline_pair.sh"
    (tmp_path / "benchmarks").mkdir()
    calls = tmp_path / "calls"
    (tmp_path / "benchmarks" / "gpu_stream.sh").write_text(
        f'sleep 0.2; echo "stream $1 KCACHE=${{KCACHE:-}}" >> {calls}\n')
    (tmp_path / "benchmarks" / "device_cache.sh").write_text(f'echo "cache $1" >> {calls}\n')
    env = {**os.environ, "KCACHE": "save", "RUNS": str(tmp_path / "runs"), "OUT": str(tmp_path)}
    subprocess.run(["bash", str(script)], cwd=tmp_path, env=env, check=True, capture_output=True)
    lines = calls.read_text().splitlines()
    assert sorted(lines[:2]) == ["stream canonical14-ewc-lam0.01-std03-s0 KCACHE=",
                                 "stream canonical14-finetune-std03-s0 KCACHE="], lines
    assert lines[2:] == ["cache save"], lines


def test_only_the_method_that_reads_a_setting_refuses_to_resume_over_it(tmp_path):
    """`ewc_lambda` is compared on resume for an `ewc` run only, and only once a penalised stage (01 on) has begun:
    the committed `ewc` run (stage 00 trained: no result depends on lambda yet) takes another lambda and keeps it in
    its state; with stage 01 begun it refuses. The `finetune` run (stored with the old default, 5000) resumes under
    any lambda."""
    from conquer_rl.cli import build_parser, stream_config

    def open_with(name, lam, run):
        args = build_parser().parse_args(runbook_stream_args(name).split() + ["--ewc-lambda", lam])
        return Stream(stream_config(args), run, log=logs.append)

    logs = []
    for name in ("canonical14-ewc-lam0.01-std03-s0", "canonical14-finetune-std03-s0"):
        run = tmp_path / name
        run.mkdir()
        (run / "state.json").write_bytes((GPU_STREAM.parent / name / "state.json").read_bytes())
        open_with(name, "0.1", run)
    ewc = tmp_path / "canonical14-ewc-lam0.01-std03-s0"
    assert json.loads((ewc / "state.json").read_text())["config"]["ewc_lambda"] == 0.1
    assert any("ewc lambda changed from 0.01 to 0.1 (no penalised stage begun)" in m for m in logs)
    (ewc / "stages" / "01-1d-cube-rough").mkdir(parents=True)
    with pytest.raises(ValueError, match="ewc_lambda was 0.1, now 0.3"):
        open_with("canonical14-ewc-lam0.01-std03-s0", "0.3", ewc)


def test_stage_init_std_starts_every_task_stage_from_that_std(tmp_path):
    """`--stage-init-std`: each task stage's training starts from the given action std (recorded in its config)
    instead of the retrieved skill's; after its iteration the skill's std is still close to it."""
    from safetensors.torch import load_file

    cfg = config(budget=1)
    cfg.stage_init_std = 0.3
    Stream(cfg, tmp_path / "s").run()
    for k, task in enumerate(TASKS):
        train_dir = tmp_path / "s" / "stages" / f"{k:02d}-{task}" / "train"
        assert json.loads((train_dir / "config.json").read_text())["init_std"] == 0.3
        std = load_file(str(train_dir / "skill.safetensors"))["std"]
        assert torch.allclose(std, torch.full_like(std, 0.3), atol=0.02), std
    base = json.loads((tmp_path / "s" / "stages" / "base" / "config.json").read_text())
    assert base["init_std"] is None  # theta's own training keeps rsl-rl's initial std


def test_finetune_is_measured(tmp_path):
    s = Stream(config("finetune"), tmp_path / "ft").run()
    R = np.array(s["R"])
    assert R.shape == (2, 2) and s["method"] == "finetune"
    assert s["bwt"] == pytest.approx(metrics.bwt(R))
    state = json.loads((tmp_path / "ft" / "state.json").read_text())
    # one shared policy: every stage's skill carries its own full backbone
    assert read_artifact(tmp_path / "ft" / state["skills"][TASKS[1]], SKILL_FORMAT)[1]["mode"] == "full"
    # measured, not assumed: the last row re-evaluates the shared policy on the first task
    assert state["R"][1][0] == pytest.approx(R[1, 0])
    # one policy passed along, as the paper's fine-tune: no library (each entry would copy a full-parameter skill)
    assert not (tmp_path / "ft" / "library").exists() and state["library_actions"] == []


def test_ewc_consolidates_a_fisher_per_stage_and_leaves_no_backup(tmp_path):
    """`ewc`: full-parameter stages with the online-EWC penalty; the consolidated diagonal Fisher (non-negative,
    finite, not all zero, of the policy mean's parameters) is kept in ewc.safetensors beside its anchor parameters,
    and no stage's backup is left."""
    from safetensors.torch import load_file

    s = Stream(config("ewc"), tmp_path / "ewc").run()
    assert np.array(s["R"]).shape == (2, 2) and s["method"] == "ewc"
    saved = load_file(str(tmp_path / "ewc" / "ewc.safetensors"))
    fisher = [v for k, v in saved.items() if k.startswith("fisher.")]
    assert fisher and all(torch.isfinite(f).all() and (f >= 0).all() for f in fisher)
    # the policy mean's parameters only: the std (no R entry depends on it) stays free for --stage-init-std
    assert not [k for k in saved if k.startswith(("fisher.distribution.", "anchor.distribution."))]
    assert sum(float(f.sum()) for f in fisher) > 0 and len(saved) > len(fisher)
    assert not list((tmp_path / "ewc").glob("ewc.before-*"))


def test_multitask_rounds_pass_one_policy_and_one_optimizer(tmp_path):
    """`multitask`: rounds of one iteration rotate one policy through the tasks; each round continues the previous
    round's Adam (its step count adds up over the rounds), and the printed table has one joint row and no FWT/BWT."""
    cfg = config("multitask")
    cfg.multitask_round = 1
    s = Stream(cfg, tmp_path / "mt").run()
    assert s["protocol"] == "final" and len(s["R"]) == 1 and s["fwt"] is None and s["bwt"] is None
    assert s["final_sr"] == pytest.approx(np.mean(s["R"][0]))
    table = format_table(s)
    assert "joint policy" in table and "FWT n/a" in table
    last = latest_checkpoint(tmp_path / "mt" / "stages" / "joint" / f"round01-{TASKS[1]}")
    adam = torch.load(last, weights_only=True)["optimizer_state_dict"]["state"]
    steps_per_iteration = cfg.mappo.num_learning_epochs * cfg.mappo.num_mini_batches
    # 2 rounds x 2 tasks, 1 iteration each: 4 iterations of steps on one optimizer (a restarted Adam would have 16)
    assert max(float(v["step"]) for v in adam.values()) == 4 * steps_per_iteration


def test_memoised_evaluations_equal_fresh_ones(uninterrupted):
    """An SR that a later row of R reads from `evals.json` is what a fresh simulation of the same files gives."""
    from conquer_rl.train import evaluate_skill

    evals = json.loads((uninterrupted / "evals.json").read_text())
    state = json.loads((uninterrupted / "state.json").read_text())
    old = state["skills"][TASKS[0]]  # stage 0's skill, memoised at stage 0 and read back for row 1 of R
    hit = next(v for v in evals.values() if v["skill"] == old and v["task"] == TASKS[0])
    fresh = evaluate_skill(str(uninterrupted / old), TASKS[0], episodes=4, seed=10_000,
                           backbone=str(uninterrupted / state["backbone"]))
    assert fresh["sr"] == hit["sr"] and fresh["mean_return"] == hit["mean_return"]
    assert state["R_task"][1][0] == state["R_task"][0][0] == hit["sr"]


def test_a_moved_stream_reads_its_files_and_memo(uninterrupted, tmp_path, monkeypatch):
    """state.json and evals.json name files relative to the run, so a run moved to another machine or directory (a
    GPU call's $OUT, then results/ in a checkout) finds its skills and memoised evaluations there."""
    import shutil

    import conquer_rl.continual.stream as stream_mod

    moved = tmp_path / "elsewhere" / "run"
    shutil.copytree(uninterrupted, moved)
    shutil.rmtree(moved / "stages" / "routing")  # left out of a GPU call's results; regenerated byte for byte
    s = Stream.open(moved)
    assert s.backbone == str(moved / "stages" / "base" / "backbone.safetensors")
    assert s.skill_of(TASKS[0]).startswith(str(moved))
    monkeypatch.setattr(stream_mod, "evaluate_skill", lambda *a, **k: pytest.fail("a memoised evaluation re-ran"))
    assert s.success_rate(s.skill_of(TASKS[0]), TASKS[0]) == s.state["R_task"][0][0]
    assert s.measured_sr(TASKS[0], TASKS[1]) == s.state["R"][0][1]  # the routed entry's skill, rewritten
    assert not (moved / "stages" / "routing").exists()  # ... in a temporary folder: a read leaves the run as it was
    assert s.write_summary()["R"] == json.loads((uninterrupted / "summary.json").read_text())["R"]


def test_an_unfinished_stream_summarises_its_finished_prefix(uninterrupted, tmp_path):
    """summary.json of a stream with stages still to run holds the metrics of its finished stages' task prefix
    (`prefix`), and the printed table says so; a finished stream has the final metrics instead."""
    import dataclasses
    import shutil

    from conquer_rl.continual.metrics import bwt, prefix_metrics

    moved = tmp_path / "run"
    shutil.copytree(uninterrupted, moved)
    s = Stream.open(moved)
    assert "prefix" not in s.write_summary()
    s.cfg = dataclasses.replace(s.cfg, tasks=s.cfg.tasks + ("1d-cube-rough",))  # the same 2 rows, of 3 tasks now
    s.state["b"] = s.state["b"] + [0.0]
    s.state["R"] = [row + [0.0] for row in s.state["R"]]
    s.state["R_task"] = [row + [0.0] for row in s.state["R_task"]]
    summary = s.write_summary()
    assert "final_sr" not in summary
    assert summary["prefix"] == {**prefix_metrics(s.state["R"], s.state["b"]),
                                 "bwt_task_aware": bwt(np.array(s.state["R_task"])[:, :2])}
    assert summary["prefix"]["final_sr"] == pytest.approx(np.mean(np.array(s.state["R"])[1, :2]))
    assert "over its first 2 tasks, Final SR" in format_table(summary)


def test_a_memo_from_other_physics_is_measured_again(uninterrupted, tmp_path, monkeypatch):
    """Memoised evaluations are keyed by the task's physics (`physics_fingerprint`: spec, solver settings, robot), so
    after a physics change (e.g. the contact gap) a resumed stream simulates again instead of reusing old SRs."""
    import dataclasses
    import shutil

    import conquer_rl.continual.stream as stream_mod
    import conquer_sim.scene as scene_mod

    run = tmp_path / "run"
    shutil.copytree(uninterrupted, run)
    s = Stream.open(run)
    skill = s.skill_of(TASKS[0])
    old_key = s._eval_key(skill, TASKS[0])
    assert old_key in s._evals
    wider = dataclasses.replace(scene_mod.SolverSettings(), gap=0.04)
    real = scene_mod.physics_fingerprint
    monkeypatch.setattr(scene_mod, "physics_fingerprint", lambda spec, settings=None: real(spec, wider))
    assert s._eval_key(skill, TASKS[0]) != old_key
    ran = []
    monkeypatch.setattr(stream_mod, "evaluate_skill", lambda *a, **k: ran.append(a[:2]) or {"sr": 0.5, "mean_return": 1.0})
    assert s.success_rate(skill, TASKS[0]) == 0.5 and ran == [(skill, TASKS[0])]


def _stream_without_evals(uninterrupted, run, log=print):
    """A copy of the finished run in `run` with its memoised evaluations removed, reopened with 2 eval workers;
    the stream and the removed evaluations."""
    import shutil

    shutil.copytree(uninterrupted, run)
    serial = json.loads((run / "evals.json").read_text())
    (run / "evals.json").unlink()
    cfg = Stream.open(run).cfg
    cfg.eval_workers = 2
    return Stream(cfg, run, log=log), serial


def _assert_same_evaluations(run, serial):
    redone = json.loads((run / "evals.json").read_text())
    assert len(serial) >= 4 and redone.keys() == serial.keys()
    for k, v in serial.items():
        assert (redone[k]["sr"], redone[k]["mean_return"]) == (v["sr"], v["mean_return"]), v


def test_worker_processes_evaluate_as_the_stream_process_does(uninterrupted, tmp_path):
    """`eval_workers`: the run's evaluations redone in 2 worker processes (a task's evaluations in one worker, in
    the env it built ahead, then reseeded) give the serial run's SR and mean return bit for bit; the worker count is
    speed only, so the run reopens under another."""
    s, serial = _stream_without_evals(uninterrupted, tmp_path / "pooled")
    try:
        s._open_pool().prepare(s.cfg.eval_episodes, s.cfg.eval_seed)
        s.evaluate_many([(str(s.out / v["skill"]), v["task"]) for v in serial.values()])
    finally:
        s._pool.close()
    _assert_same_evaluations(s.out, serial)


def test_a_failing_worker_pool_falls_back_to_the_stream_process(uninterrupted, tmp_path):
    """Workers that cannot build their envs (here: a CUDA device that does not exist) do not end the stream: its
    evaluations run in the stream's process instead, with the serial run's results, and the pool is not used again."""
    from conquer_rl.continual.eval_pool import EvalPool

    lines = []
    s, serial = _stream_without_evals(uninterrupted, tmp_path / "broken-pool", log=lines.append)
    s._pool = EvalPool(2, "cuda:99", s.cfg.tasks)
    s._pool.prepare(s.cfg.eval_episodes, s.cfg.eval_seed)
    s.evaluate_many([(str(s.out / v["skill"]), v["task"]) for v in serial.values()])
    assert s._pool is None and s.cfg.eval_workers == 1
    assert any("worker pool failed" in line for line in lines), lines
    _assert_same_evaluations(s.out, serial)


def test_a_stalled_worker_pool_falls_back_to_the_stream_process(uninterrupted, tmp_path):
    """A pool that finishes no evaluation within `eval_stall_s` (here 0.01 s: its workers are still starting) is
    taken for hung: the stream stops it at once and evaluates in its own process, with the serial run's results."""
    lines = []
    s, serial = _stream_without_evals(uninterrupted, tmp_path / "stalled-pool", log=lines.append)
    s.cfg.eval_stall_s = 0.01
    s.evaluate_many([(str(s.out / v["skill"]), v["task"]) for v in serial.values()])
    assert s._pool is None and s.cfg.eval_workers == 1
    assert any("TimeoutError: no evaluation or env build finished in 0.01 s" in line for line in lines), lines
    _assert_same_evaluations(s.out, serial)


def test_a_pool_that_still_builds_is_not_taken_for_stalled(uninterrupted, tmp_path):
    """The stall clock restarts at every env build that finishes: a cold pool whose builds finish every 0.3 s and
    whose evaluations take 1.2 s keeps its row under a 0.5 s stall (no evaluation finished in the first 0.5 s); the
    same evaluations after the last build has finished are taken for stalled."""
    import threading
    from concurrent.futures import Future

    class ColdPool:  # EvalPool's interface, with timed futures instead of processes
        def __init__(self, build_times):
            self.builds = [Future() for _ in build_times]
            for f, t in zip(self.builds, build_times):
                threading.Timer(t, f.set_result, (t,)).start()

        def builds_in_flight(self):
            return {f for f in self.builds if not f.done()}

        def submit(self, skill, task, backbone, episodes, seed):
            f = Future()
            result = {"sr": 0.25, "mean_return": 1.0, "seconds": 1.2, "build_s": 0.0}
            threading.Timer(1.2, f.set_result, (result,)).start()
            return f

        def close(self, finish=True):
            pass

    for name, build_times, stalls in (("building", (0.3, 0.6, 0.9), False), ("built", (), True)):
        lines = []
        s, serial = _stream_without_evals(uninterrupted, tmp_path / name, log=lines.append)
        s.cfg.eval_stall_s = 0.5
        s._pool = ColdPool(build_times)
        if stalls:  # the evaluations then run in the stream's process: spare the simulation
            s.success_rate = lambda skill, task: None
        s.evaluate_many([(str(s.out / v["skill"]), v["task"]) for v in serial.values()])
        assert any("worker pool failed" in line for line in lines) == stalls, lines
        if not stalls:
            assert s.cfg.eval_workers == 2 and {v["sr"] for v in s._evals.values()} == {0.25}
            assert s._evals.keys() == serial.keys()


def test_a_stream_stopped_mid_build_does_not_wait_for_its_workers():
    """A stream ending on an error or SIGTERM stops its eval workers at once; a normal end waits for their jobs
    (here: start-up and two env builds, several seconds)."""
    from conquer_rl.continual.eval_pool import EvalPool

    pool = EvalPool(1, "cpu", TASKS)
    pool.prepare(4, 0)
    time.sleep(2)  # the worker is starting
    t0 = time.perf_counter()
    pool.close(finish=False)
    assert time.perf_counter() - t0 < 2.0
    pool.prepare(4, 0)
    time.sleep(2)
    t0 = time.perf_counter()
    pool.close()
    assert time.perf_counter() - t0 > 2.0


def test_base_stage_warm_starts_from_a_backbone(uninterrupted, tmp_path, monkeypatch):
    """`base_init`: theta starts from the given backbone (another seed's fresh theta would be far from it)."""
    import dataclasses

    from conquer_rl.skills import BACKBONE_FORMAT

    monkeypatch.setattr(Stream, "success_rate", lambda self, skill, task: 0.0)  # b is not what this checks
    init = uninterrupted / "stages" / "base" / "backbone.safetensors"
    cfg = dataclasses.replace(config(), seed=11, base_init=str(init), base_iterations=1)
    s = Stream(cfg, tmp_path / "warm")
    s._base_stage()
    a, b = read_artifact(init, BACKBONE_FORMAT)[0], read_artifact(s.backbone, BACKBONE_FORMAT)[0]
    weights = [k for k in a if k.startswith("backbone.") and k.endswith(("weight", "bias")) and "norm" not in k]
    assert weights and max(float((a[k] - b[k]).abs().max()) for k in weights) < 0.02
    assert json.loads((tmp_path / "warm" / "stages" / "base" / "config.json").read_text())["backbone"] == str(init)


def test_zero_base_iterations_take_the_init_backbone_unchanged(uninterrupted, tmp_path):
    """`base_iterations=0` (the CPU demo with the shipped backbone): theta is `base_init` bit for bit, its zero-shot
    SR b_j is still measured, and 0 iterations without a backbone to take are refused."""
    import dataclasses

    from conquer_rl.skills import BACKBONE_FORMAT

    init = uninterrupted / "stages" / "base" / "backbone.safetensors"
    s = Stream(dataclasses.replace(config(), seed=12, base_init=str(init), base_iterations=0), tmp_path / "as-is")
    s._base_stage()
    a, b = read_artifact(init, BACKBONE_FORMAT), read_artifact(s.backbone, BACKBONE_FORMAT)
    assert a[0].keys() == b[0].keys() and all(torch.equal(a[0][k], b[0][k]) for k in a[0])
    assert a[1]["backbone_hash"] == b[1]["backbone_hash"]
    assert len(s.state["b"]) == len(TASKS) and all(0.0 <= v <= 1.0 for v in s.state["b"])
    with pytest.raises(ValueError, match="--base-init"):
        Stream(dataclasses.replace(config(), base_iterations=0), tmp_path / "refused")


def test_base_from_takes_another_runs_base_stage_without_training_or_simulating(uninterrupted, tmp_path,
                                                                                  monkeypatch):
    """`--base-from`: a stream that differs from a finished one only after the base stage (here `stage_init_std`)
    takes its theta bit for bit and its b from the memo (no base training, no simulation); a source whose base
    settings differ, or that has no finished base stage, is refused."""
    import dataclasses

    import conquer_rl.continual.stream as stream_mod
    from conquer_rl.skills import BACKBONE_FORMAT

    def forbidden(*a, **k):
        raise AssertionError("--base-from must not train or simulate the base stage")

    monkeypatch.setattr(stream_mod, "train", forbidden)
    monkeypatch.setattr(stream_mod, "evaluate_skill", forbidden)
    src = json.loads((uninterrupted / "state.json").read_text())
    same_base = dataclasses.replace(config(), base_init=src["config"]["base_init"])  # the CLI's shipped backbone
    s = Stream(dataclasses.replace(same_base, stage_init_std=0.3), tmp_path / "fork", base_from=uninterrupted)
    s._base_stage()
    s._commit("base")
    assert s.state["b"] == src["b"] and s.state["base_from"] == str(uninterrupted)
    a = read_artifact(uninterrupted / src["backbone"], BACKBONE_FORMAT)[0]
    b = read_artifact(s.backbone, BACKBONE_FORMAT)[0]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not list((tmp_path / "fork" / "stages" / "base").glob("model_*.pt"))
    with pytest.raises(ValueError, match="seed was 3, now 4"):
        Stream(dataclasses.replace(same_base, seed=4), tmp_path / "other-seed", base_from=uninterrupted)._base_stage()
    measured = []  # from a run on another kind of device, b is measured again (its memo does not know the device)
    monkeypatch.setattr(Stream, "success_rate", lambda self, skill, task: measured.append(task) or 0.0)
    on_gpu = Stream(dataclasses.replace(same_base, device="cuda"), tmp_path / "on-gpu", base_from=uninterrupted)
    on_gpu._base_stage()
    assert set(measured) == set(TASKS) and not on_gpu._evals
    fresh = Stream(config(), tmp_path / "unfinished")  # a run whose base stage has not finished
    with pytest.raises(ValueError, match="not finished"):
        Stream(config(), tmp_path / "from-unfinished", base_from=fresh.out)._base_stage()


def test_gpu_style_stage_writes_its_summary_at_every_checkpoint(tmp_path, monkeypatch):
    """With `resume_within_stage` (GPU streams) a stage's training is chunked at its checkpoints, so a stage spread
    over several device calls keeps complete timing in its summary."""
    import dataclasses

    monkeypatch.setattr(Stream, "success_rate", lambda self, skill, task: 0.0)  # b is not what this checks
    cfg = dataclasses.replace(config(), resume_within_stage=True,
                              mappo=MappoConfig(num_steps_per_env=8, learning_rate=1e-3, save_interval=1))
    Stream(cfg, tmp_path / "gpu-style")._base_stage()
    summary = json.loads((tmp_path / "gpu-style" / "stages" / "base" / "summary.json").read_text())
    assert [c["iterations"] for c in summary["chunks"]] == [[0, 1], [1, 2]] and summary["evaluations"] == []


def test_base_training_may_grow_until_the_base_stage_is_finished(tmp_path, monkeypatch):
    """A stream whose base stage is unfinished resumes with more `base_iterations` (its theta trains on from its
    checkpoint); once the stage is finished, or with fewer iterations, the changed config is refused."""
    import dataclasses

    cfg = dataclasses.replace(config(), base_iterations=1, resume_within_stage=True,
                              mappo=MappoConfig(num_steps_per_env=8, learning_rate=1e-3, save_interval=1))
    monkeypatch.setattr(Stream, "success_rate", lambda self, skill, task: 0.0)  # b is not what this checks
    Stream(cfg, tmp_path / "grow")._base_stage()  # trained, but not committed (as a device call cut off in b)
    more = dataclasses.replace(cfg, base_iterations=2)
    s = Stream(more, tmp_path / "grow")
    s._base_stage()
    summary = json.loads((tmp_path / "grow" / "stages" / "base" / "summary.json").read_text())
    assert summary["iterations"] == 2 and [c["iterations"] for c in summary["chunks"]] == [[0, 1], [1, 2]]
    with pytest.raises(ValueError, match="base_iterations was 2, now 1"):
        Stream(cfg, tmp_path / "grow")
    s._commit("base")
    with pytest.raises(ValueError, match="base_iterations was 2, now 3"):
        Stream(dataclasses.replace(cfg, base_iterations=3), tmp_path / "grow")


def test_leave_one_out_transfer(uninterrupted):
    from conquer_rl.continual.transfer import leave_one_out

    r = leave_one_out(uninterrupted, top_k=1)
    state = json.loads((uninterrupted / "state.json").read_text())
    assert [t["task"] for t in r["targets"]] == list(TASKS)
    for t in r["targets"]:
        own = state["entry_of_task"][t["task"]]
        assert own not in [c["entry"] for c in t["candidates"]]
        d = [c["distance"] for c in t["candidates"]]
        assert d == sorted(d) and all(0.0 <= c["sr"] <= 1.0 for c in t["candidates"])
    # the first task's skill was the only one in the library when task 2 was routed at stage 0: same SR exactly
    second = r["targets"][1]["candidates"][0]
    assert second["source_task"] == TASKS[0] and second["sr"] == state["R"][0][1]
    assert (uninterrupted / "transfer.json").is_file()


def copy_as_gpu_run(run_dir: Path, dest: Path) -> Path:
    """A copy of the CPU stream run `run_dir` whose config says cuda: a GPU run as another machine reads it."""
    import shutil

    shutil.copytree(run_dir, dest)
    state = json.loads((dest / "state.json").read_text())
    state["config"]["device"] = "cuda"
    (dest / "state.json").write_text(json.dumps(state))
    return dest


def test_transfer_on_another_device_keeps_its_own_memo(uninterrupted, tmp_path):
    """`conquer transfer DIR --device cpu --targets T` on a GPU run (here a copy of the CPU run whose config says
    cuda): the evaluations run on CPU into evals-cpu.json, the run's evals.json stays as it was, the study of the
    one target goes to transfer-cpu.json and equals the CPU run's own study of that target."""
    from conquer_rl.continual.transfer import leave_one_out

    run = copy_as_gpu_run(uninterrupted, tmp_path / "gpu-run")
    memo = (run / "evals.json").read_text()
    (run / "transfer.json").unlink(missing_ok=True)  # another test's study of the shared run
    with pytest.raises(ValueError, match="not trained tasks"):
        leave_one_out(run, top_k=1, device="cpu", targets=["1d-cube-rough"])
    r = leave_one_out(run, top_k=1, device="cpu", targets=[TASKS[1]])
    assert (run / "evals.json").read_text() == memo and len(json.loads((run / "evals-cpu.json").read_text())) == 1
    assert r["device"] == "cpu" and [t["task"] for t in r["targets"]] == [TASKS[1]]
    assert json.loads((run / "transfer-cpu.json").read_text()) == r and not (run / "transfer.json").exists()
    on_cpu = leave_one_out(uninterrupted, top_k=1)
    assert r["targets"][0] == on_cpu["targets"][1]


def test_transfer_json_is_all_that_reaches_stdout(uninterrupted, tmp_path, capsys):
    """`conquer transfer DIR --json`: the evaluations' progress lines go to stderr, stdout parses as the study (the
    seed-5 study's JSON had them mixed in); the memo is dropped so that the pairs are simulated and logged."""
    import shutil

    from conquer_rl.cli import main as cli

    run = tmp_path / "run"
    shutil.copytree(uninterrupted, run)
    (run / "evals.json").unlink()
    assert cli(["transfer", str(run), "--top-k", "1", "--json"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["top_k"] == 1 and "[eval]" in out.err and "[eval]" not in out.out


def test_backtest_on_a_stream_library(uninterrupted, tmp_path, capsys):
    """`conquer library backtest --stream DIR`: the stream's (possibly partial) library, the queries of untrained
    tasks left out, and the SRs the stream measured (never simulated again) for the misses' comparison."""
    from conquer_rl.cli import main as cli

    q = tmp_path / "queries.tsv"
    q.write_text(f"{TASKS[0]}\tone robot pushes a small cube to the goal on flat ground\n"
                 f"{TASKS[1]}\ttwo robots push a long cuboid together on flat ground\n"
                 "1d-cube-rough\tone robot pushes a cube across rough terrain\n")
    assert cli(["library", "backtest", "--stream", str(uninterrupted), "--queries", str(q), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["total"] == 2 and out["skipped_tasks"] == ["1d-cube-rough"]
    s = Stream.open(uninterrupted)
    assert s.measured_sr(TASKS[0], TASKS[0]) == s.state["R_task"][0][0]
    assert s.measured_sr(TASKS[0], TASKS[1]) == s.state["R"][0][1]  # routed to task 0's entry at stage 0
    assert s.measured_sr("1d-cube-rough", TASKS[0]) is None
    for m in out["misses"]:
        assert m["sr_own"] == s.measured_sr(m["task_id"], m["task_id"])
    # the canonical ids that the project's query files use reach the point twins' entries, with the same routing
    canonical = tmp_path / "canonical.tsv"
    canonical.write_text(q.read_text().replace("-point-mini\t", "\t"))
    assert cli(["library", "backtest", "--stream", str(uninterrupted), "--queries", str(canonical), "--json"]) == 0
    twin = json.loads(capsys.readouterr().out)
    assert twin["total"] == 2 and twin["skipped_tasks"] == ["1d-cube-rough"] and twin["hits"] == out["hits"]
    for a, b in zip(out["misses"], twin["misses"]):
        assert (a["retrieved_task"], a["sr_own"], a["sr_retrieved_on_target"]) == \
            (b["retrieved_task"], b["sr_own"], b["sr_retrieved_on_target"])


def test_backtest_evaluate_fills_the_pairs_the_stream_never_ran(uninterrupted, tmp_path, capsys):
    """`--evaluate`: a miss whose (retrieved skill, target task) pair the stream never evaluated gets its SR
    simulated with the stream's episodes and seed (and memoised), instead of an empty slot."""
    import shutil

    from conquer_rl.cli import main as cli

    run = tmp_path / "run"
    shutil.copytree(uninterrupted, run)
    s = Stream.open(run)  # forget the pair if another test's transfer study measured it in the shared run
    entry = s.library.get(s.state["entry_of_task"][TASKS[1]])
    evals = json.loads((run / "evals.json").read_text())
    evals.pop(s._eval_key(str(s.routing_file(entry)), TASKS[0]), None)
    (run / "evals.json").write_text(json.dumps(evals))
    q = tmp_path / "queries.tsv"
    q.write_text(f"{TASKS[0]}\ttwo robots push a long cuboid together on flat ground\n")
    args = ["library", "backtest", "--stream", str(run), "--queries", str(q), "--json"]
    assert cli(args) == 0
    before = json.loads(capsys.readouterr().out)["misses"]
    assert [m["retrieved_task"] for m in before] == [TASKS[1]] and before[0]["sr_retrieved_on_target"] is None
    # a fresh process, as a user runs it: the simulation's Warp output must not reach the JSON on stdout
    p = subprocess.run([sys.executable, "-m", "conquer_rl.cli", *args, "--evaluate"], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    after = json.loads(p.stdout)["misses"][0]
    s = Stream.open(run)
    assert after["sr_retrieved_on_target"] == s.measured_sr(TASKS[1], TASKS[0]) is not None
    assert after["sr_own"] == s.measured_sr(TASKS[0], TASKS[0]) == s.state["R_task"][0][0]


def test_backtest_device_reads_that_devices_memo(uninterrupted, tmp_path, capsys):
    """`--device cpu` on a GPU run (a copy of the CPU run whose config says cuda): a miss's two SRs come from
    evals-cpu.json, the memo `conquer transfer --device cpu` fills, not from the run's evals.json; without it, from
    evals.json; a pair neither memo holds stays empty."""
    from conquer_rl.cli import main as cli

    run = copy_as_gpu_run(uninterrupted, tmp_path / "gpu-run")
    s = Stream.open(run)
    entry = s.library.get(s.state["entry_of_task"][TASKS[1]])
    routed = s._eval_key(str(s.routing_file(entry)), TASKS[0])
    own = s._eval_key(s.skill_of(TASKS[0]), TASKS[0])
    gpu = json.loads((run / "evals.json").read_text())
    assert own in gpu
    (run / "evals-cpu.json").write_text(json.dumps({routed: {"sr": 0.125, "mean_return": 0.0, "task": TASKS[0]},
                                                    own: {"sr": 0.875, "mean_return": 0.0, "task": TASKS[0]}}))
    q = tmp_path / "queries.tsv"
    q.write_text(f"{TASKS[0]}\ttwo robots push a long cuboid together on flat ground\n")
    args = ["library", "backtest", "--stream", str(run), "--queries", str(q), "--json"]
    assert cli([*args, "--device", "cpu"]) == 0
    on_cpu = json.loads(capsys.readouterr().out)["misses"]
    assert [m["retrieved_task"] for m in on_cpu] == [TASKS[1]]
    assert (on_cpu[0]["sr_retrieved_on_target"], on_cpu[0]["sr_own"]) == (0.125, 0.875)
    assert cli(args) == 0
    assert json.loads(capsys.readouterr().out)["misses"][0]["sr_own"] == gpu[own]["sr"]
    (run / "evals-cpu.json").write_text(json.dumps({own: {"sr": 0.875, "mean_return": 0.0, "task": TASKS[0]}}))
    assert cli([*args, "--device", "cpu"]) == 0
    assert json.loads(capsys.readouterr().out)["misses"][0]["sr_retrieved_on_target"] is None
    with pytest.raises(SystemExit, match="need --stream"):
        cli(["library", "backtest", "--device", "cpu"])


def test_go2_stream_runs_the_gpu_streams_path_on_cpu(tmp_path, monkeypatch):
    """The canonical stream's code path with the `go2` embodiment, as the GPU stream runs it, in miniature: a base
    stage over a 1- and a 2-robot task, then a flat single-robot and a rough team stage, each with its evaluation
    row, facts descriptions and library write (the point streams above do not reach Go2 scenes, rough terrain or the
    Go2 describer facts). Episodes are cut to 100 control steps (2 s), so a failed evaluation episode is short."""
    from conquer_sim.tasks import TaskSpec

    monkeypatch.setattr(TaskSpec, "max_episode_steps", property(lambda spec: 100))
    tasks = ("1d-cube-flat", "2d-cuboid-rough")
    cfg = StreamConfig(stream=",".join(tasks), tasks=tasks, budget=1, base_iterations=1, num_envs=2,
                       eval_episodes=2, descriptions=2, mappo=MappoConfig(num_steps_per_env=4))
    s = Stream(cfg, tmp_path / "go2").run()
    assert np.array(s["R"]).shape == (2, 2) and len(s["b"]) == 2 and s["stages_done"] == len(tasks)
    lib = SkillLibrary.open(tmp_path / "go2" / "library")
    by_task = {e.task_id: e for e in lib.entries()}
    assert set(by_task) == set(tasks)
    assert by_task["2d-cuboid-rough"].facts == {"num_robots": 2, "shape": "cuboid", "terrain": "rough"}
    assert by_task["2d-cuboid-rough"].metadata["team_size"] == 2
    texts = lib.load_texts(by_task["2d-cuboid-rough"].id)
    assert len(texts) == 2 and all(t.startswith("Two robot dogs on rough terrain push") for t in texts), texts


def test_a_call_short_of_time_leaves_a_trained_stages_evaluations_to_the_next(uninterrupted, tmp_path, monkeypatch):
    """`--time-limit`: a stage whose training ends with less of the call's time left than the last stage's
    evaluations took stops before them (`EvaluationsDeferred`, exit status 0), with nothing of the stage evaluated or
    committed; with time enough, without a limit, or before any stage's evaluations were timed, it evaluates."""
    import shutil

    from conquer_rl import cli
    from conquer_rl.continual import stream as stream_mod
    from conquer_rl.continual.stream import EvaluationsDeferred

    assert cli.build_parser().parse_args(["stream", "--time-limit", "300"]).time_limit == 300
    timed = json.loads((uninterrupted / "state.json").read_text())["evaluation_seconds"]
    assert len(timed) == len(TASKS) and all(t > 0 for t in timed)  # every task stage's evaluations, timed

    class Evaluating(Exception):
        pass

    def evaluate(*_, **__):
        raise Evaluating

    run = tmp_path / "run"
    shutil.copytree(uninterrupted, run)
    committed = (run / "state.json").read_text()
    monkeypatch.setattr(stream_mod, "train", lambda *a, **k: None)  # stage 01's training is done (its skill is there)
    monkeypatch.setattr(Stream, "success_rate", evaluate)
    s = Stream.open(run, log=lambda *_: None)
    s.cfg.resume_within_stage = True  # as on a GPU: the stage's trained skill stays for the next call
    for limit, last, stops in ((60.0, [100.0], True), (60.0, [10.0], False), (None, [100.0], False),
                               (60.0, [], False)):
        s.time_limit_s, s.state["evaluation_seconds"] = limit, last
        with pytest.raises(EvaluationsDeferred if stops else Evaluating) as raised:
            s._task_stage(1)
        if stops:
            assert raised.value.code == 0 and (run / "state.json").read_text() == committed
            assert (run / "stages" / f"01-{TASKS[1]}" / "train" / "skill.safetensors").is_file()


def test_a_stopped_call_counts_its_seconds_and_keeps_the_last_finished_state(uninterrupted, tmp_path):
    """A call stopped mid-stage (SIGTERM's `StopRequested`, here a KeyboardInterrupt) adds its seconds to wall_s in
    state.json, and only them: what the unfinished stage put in the state in memory (a route) is not written."""
    import shutil

    shutil.copytree(uninterrupted, tmp_path / "run")
    before = json.loads((tmp_path / "run" / "state.json").read_text())
    s = Stream.open(tmp_path / "run", log=lambda *_: None)

    def stopped_mid_stage(stages):
        s.state["routes"].append({"task": "unfinished", "source": None})
        time.sleep(0.3)
        raise KeyboardInterrupt

    s._run_stages = stopped_mid_stage
    with pytest.raises(KeyboardInterrupt):
        s.run()
    after = json.loads((tmp_path / "run" / "state.json").read_text())
    assert after.pop("wall_s") - before.pop("wall_s") >= 0.3 and after == before


def test_a_stage_names_every_card_it_ran_on(uninterrupted, tmp_path):
    """A stage resumed on another machine names every card of its training and the one that evaluated it, and the
    stream's `card` lists each card once."""
    import shutil

    from conquer_rl.train import card_name

    shutil.copytree(uninterrupted, tmp_path / "run")
    s = Stream.open(tmp_path / "run", log=lambda *_: None)
    (tmp_path / "run" / "stages" / "zz" / "train").mkdir(parents=True)
    (tmp_path / "run" / "stages" / "zz" / "train" / "summary.json").write_text(json.dumps(
        {"cards": [{"from_iteration": 0, "card": "NVIDIA H200"}, {"from_iteration": 150, "card": "NVIDIA H100"}]}))
    s._commit("zz")
    here = card_name("cpu")
    assert s.state["stage_cards"]["zz"] == f"NVIDIA H200, NVIDIA H100, {here}"
    card = json.loads((tmp_path / "run" / "summary.json").read_text())["card"]
    assert card.split(", ").count(here) == 1 and {"NVIDIA H200", "NVIDIA H100"} <= set(card.split(", "))


def test_ewc_lambda_sweep_measures_how_far_the_penalty_holds_the_policy(tmp_path):
    """`benchmarks/ewc_lambda.py` on a finished finetune stream: from stage 00's skill and its folded Fisher, the
    second task is trained under each lambda (the penalty reaches the optimizer: another lambda, other weights from
    the same seed), its SRs and parameter movement measured and written, and each rule picks its lambda: `plasticity`
    the largest within the tolerance of lambda 0's SR on the new task, `mean` the best mean SR over the transition's
    tasks. (Under Adam a huge lambda does not hold the weights still: the normalised penalty step makes them oscillate
    about the anchor by about the learning rate, 0.014 rms here against 0.003 for lambda 0 after 2 iterations, which
    is why lambda is swept rather than taken large.)"""
    sweep = load_benchmark("ewc_lambda")
    run = tmp_path / "ft"
    Stream(config("finetune", budget=1), run, log=lambda *_: None).run()
    fisher = tmp_path / "sweep" / "ewc-before-stage01.safetensors"
    fisher.parent.mkdir()
    sweep.fold_fisher(run, "cpu", fisher, 1)
    free, held = (sweep.sweep_one(run, lam, fisher, tmp_path / "sweep", 2, "cpu") for lam in (0.0, 1e7))
    assert 0 < free["mean_param_rms_change"] != held["mean_param_rms_change"] > 0
    assert json.loads((tmp_path / "sweep" / "lambda-1e+07.json").read_text()) == held
    assert {free["new_task"], free["first_task"]} == set(TASKS) and 0 <= held["sr_new"] <= 1
    assert free["mean_sr"] == (free["sr_new"] + free["sr_first"]) / 2 and free["sr_earlier"] == {
        TASKS[0]: free["sr_first"]}
    results = [{**free, "sr_new": 0.8, "mean_sr": 0.7}, {**held, "sr_new": 0.75, "mean_sr": 0.8}]
    assert sweep.choose(results, 0.10, "plasticity") == 1e7 and sweep.choose(results, 0.01, "plasticity") == 0.0
    assert sweep.choose(results, 0.0, "mean") == 1e7
    assert sweep.choose([results[0], {**results[1], "mean_sr": 0.6}], 0.0, "mean") == 0.0


def test_ewc_lambda_sweep_at_a_later_transition_folds_every_earlier_task(tmp_path):
    """`--stage K`: the Fisher is folded online over tasks 0..K-1 (decay times the first task's plus the second's, each
    at its stage's skill, repeatable for a seed; the anchor at stage K-1's skill), task K trains from stage K-1's
    skill, and every earlier task is measured."""
    from safetensors.torch import load_file

    from conquer_rl.continual.baselines import consolidate_fisher

    sweep = load_benchmark("ewc_lambda")
    tasks = (*TASKS, "1d-tri-flat-point-mini-2s")
    run = tmp_path / "ft"
    cfg = dataclasses.replace(config("finetune", budget=1), stream=",".join(tasks), tasks=tasks)
    Stream(cfg, run, log=lambda *_: None).run()
    s = Stream.open(run, log=lambda *_: None)
    fisher, first, second = (tmp_path / f"{n}.safetensors" for n in ("both", "first", "second"))
    sweep.fold_fisher(run, "cpu", fisher, 2)
    for f, k in ((first, 0), (second, 1)):
        consolidate_fisher(f, s.skill_of(tasks[k]), tasks[k], s.backbone, s.cfg.ewc_decay, "cpu", seed=s.cfg.seed)
    both, one, two = (load_file(str(f)) for f in (fisher, first, second))
    anchors = [k for k in both if k.startswith("anchor.")]
    assert all(torch.equal(both[k], two[k]) for k in anchors) and any(not torch.equal(both[k], one[k])
                                                                      for k in anchors)
    for k in (k for k in both if k.startswith("fisher.")):
        assert torch.allclose(both[k], two[k] + s.cfg.ewc_decay * one[k], rtol=1e-5, atol=1e-12), k
    r = sweep.sweep_one(run, 1.0, fisher, tmp_path / "sweep", 1, "cpu", stage=2)
    assert r["stage"] == 2 and r["new_task"] == tasks[2] and list(r["sr_earlier"]) == list(tasks[:2])
    assert abs(r["mean_sr"] - (r["sr_new"] + sum(r["sr_earlier"].values())) / 3) < 1e-12


def test_ewc_fisher_is_the_mean_squared_per_sample_score(tmp_path):
    """`empirical_fisher`: for every policy-mean parameter, the mean over observations of the squared gradient of one
    observation's log-likelihood of its sampled action (checked against autograd, one observation at a time, with the
    same seeded draws); the action std is not among the parameters."""
    from conquer_rl.continual.baselines import empirical_fisher
    from conquer_rl.train import build_actor

    torch.manual_seed(0)
    actor = build_actor(TASKS[0], "cpu", mode="full")
    actor.eval()
    from conquer_sim.env import PushEnv

    env = PushEnv(TASKS[0], num_envs=6, device="cpu", seed=0)
    obs = env.reset()["policy"].reshape(6 * env.num_robots, -1)[:6]
    env.close()
    fisher, params = empirical_fisher(actor, obs, seed=5, batch=4)
    assert params and not [n for n in params if n.startswith("distribution.")]
    g = torch.Generator().manual_seed(5)
    want = {n: torch.zeros_like(p) for n, p in params.items()}
    std = actor.distribution.std_param.detach()
    for idx in torch.randperm(6, generator=g).split(4):
        with torch.no_grad():
            mean = actor.mlp(obs[idx])
        a = mean + std * torch.randn(mean.shape, generator=g)
        for k in range(len(idx)):
            actor.zero_grad()
            torch.distributions.Normal(actor.mlp(obs[idx][k:k + 1]), std).log_prob(a[k:k + 1]).sum().backward()
            for n, p in params.items():
                want[n] += (p.grad if p.grad is not None else torch.zeros_like(p)) ** 2 / 6
    for n in params:
        assert torch.allclose(fisher[n], want[n], rtol=1e-4, atol=1e-8), n


def test_ewc_lambda_reaches_the_stream_config():
    """`conquer stream --ewc-lambda L` sets the penalty weight the stream's `ewc` stages use; without it the
    config takes StreamConfig's default (the committed sweep's choice)."""
    from conquer_rl.cli import build_parser, stream_config

    args = ["stream", "--method", "ewc", "--stream", ",".join(TASKS)]
    assert stream_config(build_parser().parse_args(args + ["--ewc-lambda", "10"])).ewc_lambda == 10.0
    assert stream_config(build_parser().parse_args(args)).ewc_lambda == StreamConfig.ewc_lambda == 0.01


def test_the_default_ewc_lambda_is_the_committed_sweeps_choice(tmp_path):
    """The stop-52 sweeps of the first transition (two device calls) merged by `ewc_lambda.py --from-results` choose,
    under the plasticity rule they were run with, the lambda that is StreamConfig's default and that the restarted Go2
    `ewc` run was begun with; stop 53's sweep of stage 02 chooses it too under the default (mean) rule."""
    import shutil

    root = Path(__file__).resolve().parents[1]
    script = str(root / "benchmarks" / "ewc_lambda.py")

    def merged(committed: str, *rule: str) -> dict:
        """The committed sweep `benchmarks/results/<committed>/`'s lambda-*.json merged afresh (`--from-results`)."""
        out = tmp_path / committed
        out.mkdir()
        for f in (root / "benchmarks" / "results" / committed).glob("lambda-*.json"):
            shutil.copy(f, out)
        subprocess.run([sys.executable, script, "--run", "results/gpu/canonical14-finetune-std03-s0", "--out", str(out),
                        *rule, "--from-results"], check=True, capture_output=True)
        sweep = json.loads((out / "sweep.json").read_text())
        assert sweep == json.loads((root / "benchmarks" / "results" / committed / "sweep.json").read_text())
        return sweep

    sweep = merged("ewc_lambda", "--rule", "plasticity")
    assert len(sweep["results"]) == 7 and sweep["chosen_lambda"] == StreamConfig.ewc_lambda
    run = json.loads((GPU_STREAM.parent / "canonical14-ewc-lam0.01-std03-s0" / "state.json").read_text())
    assert run["config"]["ewc_lambda"] == sweep["chosen_lambda"]
    sweep02 = merged("ewc_lambda_stage02")  # stop 53's sweep of stage 02, where `finetune` forgets, under the mean rule
    assert {r["stage"] for r in sweep02["results"]} == {2} and sweep02["chosen_lambda"] == StreamConfig.ewc_lambda
    other_transition = {**sweep["results"][0], "lambda": 5.0, "stage": 2}
    (tmp_path / "ewc_lambda" / "lambda-5.json").write_text(json.dumps(other_transition))
    mixed = subprocess.run([sys.executable, script, "--run", "x", "--out", str(tmp_path / "ewc_lambda"),
                            "--from-results"], capture_output=True, text=True)
    assert mixed.returncode == 2 and "sweeps of several transitions" in mixed.stderr
