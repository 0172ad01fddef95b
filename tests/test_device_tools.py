"""The device-call tools that run here: CUDA binaries compiled on this CPU-only machine restore like a kernel cache
saved on a device machine, and a stream's device call (with a stand-in interpreter) continues and prunes as the
next call needs."""

import io
import json
import os
import pathlib
import subprocess
import sys
import tarfile

import warp as wp

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import warp_aot_cache  # noqa: E402


@wp.kernel
def _double(x: wp.array(dtype=float)):
    i = wp.tid()
    x[i] = 2.0 * x[i]


def test_aot_parts_restore_like_a_device_cache(tmp_path):
    x = wp.array([1.0, 2.0], dtype=float, device="cpu")
    wp.launch(_double, dim=2, inputs=[x], device="cpu")  # loads the module, as a scene step does
    assert _double.module in warp_aot_cache.loaded_modules()
    binaries = warp_aot_cache.compile_for_device([_double.module])
    assert [b.name.endswith(".sm90.cubin") for b in binaries] == [True] and binaries[0].stat().st_size > 0
    parts = warp_aot_cache.pack(binaries, tmp_path / "kc")
    assert [p.name for p in parts] == ["kcache.0"]
    cache = tmp_path / "restored"
    env = {**os.environ, "WARP_CACHE_PATH": str(cache), "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")}
    out = subprocess.run(["bash", "benchmarks/device_cache.sh", "restore", str(tmp_path / "kc")], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True).stdout
    assert "kernel cache restored: 1 Warp modules" in out
    restored = list(cache.rglob("*.sm90.cubin"))
    assert [p.read_bytes() for p in restored] == [binaries[0].read_bytes()]
    assert (restored[0].parent / (restored[0].parent.name + ".meta")).is_file()


_FAKE_PYTHON = """#!{python}
# python3 of a device call, in miniature: pip is a no-op and `-m conquer_rl.cli stream` is a stream that checkpoints
# two iterations per call of an unfinished stage after a finished one; any other use is the real interpreter
import json, os, pathlib, sys
if sys.argv[1:3] == ["-m", "pip"]:
    sys.exit(0)
if sys.argv[1:3] == ["-m", "conquer_rl.cli"]:
    run = pathlib.Path(sys.argv[sys.argv.index("--out") + 1])
    calls = run / "calls.txt"
    n = len(calls.read_text().split()) if calls.is_file() else 0
    calls.write_text((calls.read_text() if n else "") + f"{{n}} ")
    (run / "args.txt").write_text(" ".join(sys.argv[3:]))
    for d in ("stages/00-a/train", "stages/01-b/train", "stages/routing"):
        (run / d).mkdir(parents=True, exist_ok=True)
    (run / "stages/00-a/train/model_9.pt").write_text("finished stage")
    (run / f"stages/00-a/train/events.out.tfevents.{{n}}").write_text(f"finished stage's events, call {{n}}")
    (run / f"stages/01-b/train/events.out.tfevents.{{n}}").write_text(f"unfinished stage's events, call {{n}}")
    (run / "stages/00-a/init_skill.safetensors").write_text("retrieved skill")
    (run / "stages/routing/r.safetensors").write_text("regenerated")
    for d in ("library", "library.before-01-b"):
        (run / d).mkdir(exist_ok=True)
    (run / "library/index.json").write_text("entry of 00-a")
    # the unfinished stage's backup of the library: as the library in the first call, before its update in the second
    (run / "library.before-01-b/index.json").write_text("entry of 00-a" if n == 0 else "before 01-b's entry")
    for it in (2 * n, 2 * n + 1):
        (run / f"stages/01-b/train/model_{{it}}.pt").write_text(str(it))
    (run / "state.json").write_text(json.dumps({{"done": ["base", "00-a"]}}))
    print("[stream] call", n)
    print("#" * 80)
    print("\\x1b[1m   Learning iteration 0/2   \\x1b[0m \\n\\n   Total steps: 96 \\n   Steps per second: 1000 \\n"
          "   Mean reward: 1.50\\n   Episode_Reward/alive: 0.10\\n   Metrics/success_rate: 0.2500\\n" + "-" * 80 +
          "\\n   Iteration time: 0.10s\\n   Time elapsed: 0:00:01\\n   ETA: 0:00:01\\n")
    sys.exit(0)
os.execv({python!r}, [{python!r}] + sys.argv[1:])
"""


def _device_stubs(root, fake_python: str):
    """`root/stub` with the stand-in python3 (`fake_python`) and an nvidia-smi naming an H100: PATH it first."""
    stub = root / "stub"
    stub.mkdir()
    (stub / "python3").write_text(fake_python.format(python=sys.executable))
    (stub / "nvidia-smi").write_text("#!/bin/sh\necho 'NVIDIA H100 80GB HBM3, 81559 MiB'\n")
    for f in stub.iterdir():
        f.chmod(0o755)
    return stub


def _gpu_stream_call(root, out, runs=None) -> dict:
    """One `gpu_stream.sh` call in `root` with the stand-in python3: {archive member: text} of the archive it wrote,
    and its printout under "stdout"."""
    out.mkdir()
    env = {**os.environ, "PATH": f"{root / 'stub'}:{os.environ['PATH']}", "OUT": str(out), "LIMIT": "30"}
    env.pop("RUNS", None)
    if runs:
        env["RUNS"] = str(runs)
    done = subprocess.run(["bash", "benchmarks/gpu_stream.sh", "s", "--stream", "x"], cwd=root, env=env, check=True,
                          capture_output=True, text=True)
    parts = sorted(out.glob("s.tar.*"), key=lambda p: int(p.suffix[1:]))  # 15 MiB parts (16 MiB a file comes back)
    assert [p.name for p in parts] == [f"s.tar.{i}" for i in range(len(parts))] and parts
    with tarfile.open(fileobj=io.BytesIO(b"".join(p.read_bytes() for p in parts))) as tar:
        members = {m.name: tar.extractfile(m).read().decode(errors="replace") for m in tar.getmembers() if m.isfile()}
    return {**members, "stdout": done.stdout}


def test_gpu_stream_call_continues_on_a_warm_machine_and_returns_only_what_resumes(tmp_path):
    """`benchmarks/gpu_stream.sh`: a call starts from the repository's copy of the stream, or with RUNS from the copy
    an earlier call left on the machine; its archive keeps the newest checkpoint of the unfinished stage only, no
    checkpoint or retrieved-skill copy of a finished stage, no routing files and no library backup that equals the
    library, and its log one line per iteration."""
    root = tmp_path / "repo"
    (root / "benchmarks").mkdir(parents=True)
    for script in ("gpu_stream.sh", "compact_log.py", "compact_stream.py"):
        (root / "benchmarks" / script).write_bytes((ROOT / "benchmarks" / script).read_bytes())
    (root / "results" / "gpu" / "s").mkdir(parents=True)
    (root / "results" / "gpu" / "s" / "evals.json").write_text("{}")
    _device_stubs(root, _FAKE_PYTHON)
    runs = tmp_path / "runs"
    first = _gpu_stream_call(root, tmp_path / "out1", runs)
    assert first["s/evals.json"] == "{}" and first["s/calls.txt"] == "0 "
    # the stream knows the call's limit (LIMIT=30 less 15 s for the start), so it can leave a row to the next call
    assert first["s/args.txt"].startswith("stream --device cuda --out ") and " --time-limit 15 " in first["s/args.txt"]
    assert sorted(k for k in first if k.startswith("s/stages/")) == [
        "s/stages/00-a/train/tfevents.tar.xz", "s/stages/01-b/train/events.out.tfevents.0",
        "s/stages/01-b/train/model_1.pt"]  # a finished stage's TensorBoard events packed, an unfinished one's as they are
    # rsl-rl's console block of an iteration is one line of the log (the log is carried with every later call)
    assert first["s/stream.log"] == ("[stream] call 0\n[it 0/2] steps/s=1000 reward=1.50 success_rate=0.2500 "
                                     "it_time=0.10s\n")  # rsl-rl's ETA is wrong across chunks
    # the unfinished stage's library backup only while it differs from the library (the stage wrote its entry)
    assert first["s/library/index.json"] == "entry of 00-a" and "s/library.before-01-b/index.json" not in first
    (root / "results" / "gpu" / "s" / "evals.json").write_text("stale")  # a warm machine's copy wins
    second = _gpu_stream_call(root, tmp_path / "out2", runs)
    assert second["s/library.before-01-b/index.json"] == "before 01-b's entry"
    assert second["s/evals.json"] == "{}" and second["s/calls.txt"] == "0 1 "
    # a call shows its own log lines only (at stop 43 an earlier call's lines read as stages run again)
    assert "[stream] call 0" in first["stdout"]
    assert "[stream] call 1" in second["stdout"] and "[stream] call 0" not in second["stdout"]
    assert sorted(k for k in second if k.startswith("s/stages/") and "events.out" not in k) == [
        "s/stages/00-a/train/tfevents.tar.xz", "s/stages/01-b/train/model_3.pt"]
    with tarfile.open(runs / "s/stages/00-a/train/tfevents.tar.xz") as pack:  # the second call's events join the first's
        assert {m.name: pack.extractfile(m).read().decode() for m in pack.getmembers()} == {
            "events.out.tfevents.0": "finished stage's events, call 0",
            "events.out.tfevents.1": "finished stage's events, call 1"}
    big = os.urandom(20 << 20)  # a stream larger than one file that comes back: parts of 15 MiB that join to it
    (root / "results" / "gpu" / "s" / "tfevents.bin").write_bytes(big)
    cold = _gpu_stream_call(root, tmp_path / "out3")  # no RUNS: from the repository's copy, nothing left behind
    assert cold["s/evals.json"] == "stale" and cold["s/calls.txt"] == "0 "
    assert cold["s/tfevents.bin"] == big.decode(errors="replace")
    assert [p.stat().st_size <= 15 << 20 for p in sorted((tmp_path / "out3").glob("s.tar.*"))] == [True, True]
    assert not (tmp_path / "out3" / "s").exists()


_FAKE_TRAIN_PYTHON = """#!{python}
# python3 of a device call, in miniature: pip is a no-op and `-m conquer_rl.cli train` logs which call it is
import os, pathlib, sys
if sys.argv[1:3] == ["-m", "pip"]:
    sys.exit(0)
if sys.argv[1:3] == ["-m", "conquer_rl.cli"]:
    run = pathlib.Path(sys.argv[sys.argv.index("--out") + 1])
    resumed = "--resume" in sys.argv
    (run / "config.json").write_text("{{}}")
    print(f"[train] call {{'resumed' if resumed else 'first'}}")
    sys.exit(0)
os.execv({python!r}, [{python!r}] + sys.argv[1:])
"""


def test_gpu_train_call_resumes_from_the_repository_and_shows_its_own_lines(tmp_path):
    """`benchmarks/gpu_train.sh`: a run committed under results/gpu/NAME is resumed (`--resume`) from there, and a call
    prints its own train.log lines only, not those of the calls before it (the log is carried and appended)."""
    root = tmp_path / "repo"
    (root / "benchmarks").mkdir(parents=True)
    (root / "benchmarks" / "gpu_train.sh").write_bytes((ROOT / "benchmarks" / "gpu_train.sh").read_bytes())
    stub = _device_stubs(root, _FAKE_TRAIN_PYTHON)
    printed = []
    for k in range(2):
        out = tmp_path / f"out{k}"
        out.mkdir()
        env = {**os.environ, "PATH": f"{stub}:{os.environ['PATH']}", "OUT": str(out), "LIMIT": "30"}
        done = subprocess.run(["bash", "benchmarks/gpu_train.sh", "r", "10", "--task", "x"], cwd=root, env=env,
                              check=True, capture_output=True, text=True)
        printed.append(done.stdout)
        with tarfile.open(out / "r.tar") as tar:  # what the next call carries: the committed run
            tar.extractall(root / "results" / "gpu")
    assert "[train] call first" in printed[0]
    assert "[train] call resumed" in printed[1] and "[train] call first" not in printed[1]
    log = (root / "results" / "gpu" / "r" / "train.log").read_text()
    assert log.splitlines() == ["[train] call first", "[train] call resumed"]


def test_paired_ends_counts_discordant_worlds_and_refuses_device_draws():
    """`benchmarks/paired_ends.py`: world-by-world agreement of two runs of the same starts, McNemar's exact p by
    hand (0 against 5 discordant worlds: 2/32; 1 against 9: 2 * 11/1024), and a CUDA run without --host-draws
    (other starts) refused; several pairs pooled by summing their counts."""
    import paired_ends
    import pytest

    assert paired_ends.mcnemar_exact(0, 5) == 2 / 32
    assert paired_ends.mcnemar_exact(9, 1) == 2 * 11 / 1024
    assert paired_ends.mcnemar_exact(3, 3) == 1.0 and paired_ends.mcnemar_exact(0, 0) == 1.0
    ends = lambda *e: [{"end": x, "step": 1} for x in e]  # noqa: E731
    cpu = {"task": "t", "worlds": 4, "seed": 1, "device": "cpu (2 cores)",
           "worlds_detail": ends("success", "success", "fall", "time_out")}
    gpu = {"task": "t", "worlds": 4, "seed": 1, "device": "NVIDIA H100", "host_draws": True,
           "worlds_detail": ends("success", "fall", "success", "fall")}
    r = paired_ends.compare(cpu, gpu)
    assert (r["both"], r["only_a"], r["only_b"], r["neither"]) == (1, 1, 1, 1)
    assert (r["successes_a"], r["successes_b"], r["mcnemar_p"]) == (2, 2, 1.0)
    with pytest.raises(SystemExit, match="host-draws"):
        paired_ends.compare(cpu, {**gpu, "host_draws": False})
    with pytest.raises(SystemExit, match="seed"):
        paired_ends.compare(cpu, {**gpu, "seed": 2})
    pooled = paired_ends.pool([r, {**r, "task": "u", "only_a": 8, "both": 0, "successes_a": 9}])
    assert (pooled["task"], pooled["worlds"], pooled["only_a"], pooled["only_b"]) == ("t+u", 8, 9, 2)
    assert pooled["successes_a"] == 11 and pooled["mcnemar_p"] == paired_ends.mcnemar_exact(9, 2)


def test_compact_stream_drops_the_backups_a_resumed_baseline_stage_takes_again(tmp_path):
    """`benchmarks/compact_stream.py` on an unfinished `ewc` stage: the backup of its consolidated Fisher goes while it
    equals `ewc.safetensors` (the stage has not folded its own Fisher in), and the no-library marker backup goes;
    the resumed stage then takes the same backup again, so a kill after the fold still restores it. A backup that
    differs (the fold happened) stays."""
    import compact_stream

    from conquer_rl.continual.stream import Stream

    run = tmp_path / "run"
    (run / "library.before-00-a").mkdir(parents=True)
    (run / "library.before-00-a" / "NO_LIBRARY").touch()
    (run / "state.json").write_text(json.dumps({"done": ["base"]}))
    (run / "ewc.safetensors").write_bytes(b"F after base")
    (run / "ewc.before-00-a.safetensors").write_bytes(b"F after base")
    compact_stream.compact(run)
    assert not (run / "library.before-00-a").exists() and not (run / "ewc.before-00-a.safetensors").exists()
    stream = Stream.__new__(Stream)  # the resumed stage's bookkeeping only
    stream.out = run
    stream._restore_or_keep_ewc("00-a")
    assert (run / "ewc.before-00-a.safetensors").read_bytes() == b"F after base"
    (run / "ewc.safetensors").write_bytes(b"F after base and 00-a")  # the stage folded its Fisher in, then was killed
    compact_stream.compact(run)
    assert (run / "ewc.before-00-a.safetensors").read_bytes() == b"F after base"
    stream._restore_or_keep_ewc("00-a")  # the next call's rerun of the stage starts from the Fisher it found
    assert (run / "ewc.safetensors").read_bytes() == b"F after base"


def test_device_tree_slims_to_the_kept_results_and_back(tmp_path):
    """`benchmarks/device_tree.sh slim KEEP`: the checkout holds the code and the kept results only (the tree a device
    call carries); `back` restores the original branch with every result and removes the slim branch."""
    repo = tmp_path / "repo"
    for rel, text in [("code.py", "x = 1\n"), ("results/gpu/a/state.json", "{}"), ("results/gpu/b/big.bin", "b" * 999),
                      ("results/cpu/c.json", "{}"), ("benchmarks/device_tree.sh",
                                                     (ROOT / "benchmarks" / "device_tree.sh").read_text())]:
        (repo / rel).parent.mkdir(parents=True, exist_ok=True)
        (repo / rel).write_text(text)

    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}  # a fresh machine may have no git identity: the slim branch commits

    def run(*args):
        return subprocess.run(args, cwd=repo, env=env, check=True, capture_output=True, text=True).stdout

    def git(*args):
        return run("git", *args)

    git("init", "-q", "-b", "main")
    git("add", "-A")
    git("commit", "-qm", "all")
    assert "on device-slim" in run("bash", "benchmarks/device_tree.sh", "slim", "results/gpu/a")
    assert sorted(git("ls-files").split()) == ["benchmarks/device_tree.sh", "code.py", "results/gpu/a/state.json"]
    assert not (repo / "results/gpu/b").exists() and not (repo / "results/cpu").exists()
    run("bash", "benchmarks/device_tree.sh", "back")
    assert git("rev-parse", "--abbrev-ref", "HEAD").strip() == "main" and "device-slim" not in git("branch")
    assert (repo / "results/gpu/b/big.bin").read_text() == "b" * 999 and (repo / "results/cpu/c.json").exists()


def test_device_parts_cut_the_blobs_end_to_end_and_refuse_a_tree_that_leaves_no_room(tmp_path):
    """`benchmarks/device_parts.sh` lays the packed blobs end to end into equal parts q1..qN, each with the manifest
    and its stage script; on a tree too large to carry a part beside it, it refuses, names the slim tree, and leaves
    the parts it had. results/ does not count: the staging calls carry the slim tree, which holds it back (the full
    tree with results/ was 66.8 MB at stop 56, and cutting there once failed with a negative part size)."""
    repo = tmp_path / "repo"
    blobs = repo / ".device-wheels" / "blobs"
    blobs.mkdir(parents=True)
    (repo / ".gitignore").write_text(".device-wheels/\n")
    (repo / "code.py").write_text("x = 1\n")
    data = {name: os.urandom(n) for name, n in
            [("site.tar.xz", 3000), ("warp-clang.so.xz", 2000), ("minilm.tar.xz", 1000)]}
    for name, b in data.items():
        (blobs / name).write_bytes(b)
    subprocess.run(["git", "init", "-q"], cwd=repo, check=True)
    script = str(ROOT / "benchmarks" / "device_parts.sh")
    subprocess.run(["bash", script], cwd=repo, check=True, capture_output=True, env={**os.environ, "PART_BYTES": "2500"})
    dw = repo / ".device-wheels"
    parts = [sorted((dw / f"q{i}").glob("part.*")) for i in (1, 2, 3)]
    assert [len(p) for p in parts] == [1, 1, 1] and not (dw / "q4").exists()
    assert [p[0].stat().st_size for p in parts] == [2000, 2000, 2000]
    assert b"".join(p[0].read_bytes() for p in parts) == b"".join(data.values())
    manifest = json.loads((dw / "q3" / "manifest.json").read_text())
    assert manifest["parts"] == 3 and [b["name"] for b in manifest["blobs"]] == list(data)
    assert (dw / "q2" / "stage.sh").read_text().startswith("#!/usr/bin/env bash")

    with open(repo / "results.bin", "wb") as f:  # an untracked 66 MB file: the tree leaves a part nothing
        f.truncate(66 * 1048576)
    done = subprocess.run(["bash", script], cwd=repo, capture_output=True, text=True)
    assert done.returncode == 1 and "bash benchmarks/device_tree.sh slim" in done.stderr, done.stderr
    assert b"".join(sorted((dw / f"q{i}").glob("part.*"))[0].read_bytes() for i in (1, 2, 3)) == b"".join(data.values())

    (repo / "results").mkdir()
    (repo / "results.bin").rename(repo / "results" / "run.bin")  # the same 66 MB, now under results/
    subprocess.run(["bash", script], cwd=repo, check=True, capture_output=True)
    assert sorted(p.name for p in dw.glob("q*")) == ["q1"]  # one part of the 64 MiB less the code and the headroom
    assert b"".join(p.read_bytes() for p in sorted((dw / "q1").glob("part.*"))) == b"".join(data.values())


def test_stream_it_times_splits_the_log_by_call_and_stage(tmp_path):
    """`benchmarks/stream_it_times.py`: each `[stream] stage` line opens a stretch (one call's training of one
    stage); a stretch without iterations (a call that only evaluated) gives no record; the packed log reads alike."""
    import lzma

    import stream_it_times

    it = "[it {}/500] steps/s=1 collect=0.1s learn=0.1s success_rate=0.5 it_time={}s"
    log = "\n".join(["[stream] stage 1/2 00-a (finetune); 0 s this call", it.format(0, 9.0), it.format(1, 0.5),
                     it.format(2, 0.7), "[stream] stage 1/2 00-a (finetune); 0 s this call",
                     "resuming /tmp/x from model_2.pt (iteration 3)", it.format(3, 1.25), it.format(4, 1.75),
                     "[stream] stage 2/2 01-b (finetune); 0 s this call", "[stream] finished 01-b; ETA 0 s"])
    got = stream_it_times.stretches(log)
    assert got == [{"stage": "00-a", "iterations": [0, 2], "n": 3, "median_it_s": 0.7, "min_it_s": 0.5,
                    "max_it_s": 9.0},
                   {"stage": "00-a", "iterations": [3, 4], "n": 2, "median_it_s": 1.5, "min_it_s": 1.25,
                    "max_it_s": 1.75}]
    (tmp_path / "stream.log.xz").write_bytes(lzma.compress(log.encode()))
    assert stream_it_times.read_log(tmp_path) == log
