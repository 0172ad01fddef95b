"""SkillLibrary (retrieval, duplicate gate, atomicity under kill -9, checksums, embedder isolation), the tau
calibration and the semantic-access backtest, with the real MiniLM embedder (HashEmbedder only for file plumbing)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from conquer_rl.backtest import (HELDOUT_QUERIES, PROJECT_QUERIES, BacktestError, build_scripted_library,
                                 load_queries, measure_distances, plausible_rollouts, run_backtest)
from conquer_rl.library import (DEFAULT_TAU, EmbedderMismatchError, LibraryCorruptError, LibraryError,
                                SkillLibrary)
from conquer_rl.semantics.describer import FactsDescriber, TaskFacts, describe_skill
from conquer_rl.semantics.embedder import HashEmbedder, MiniLMEmbedder
from conquer_sim.tasks import CANONICAL_TASK_IDS, get_task

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def minilm():
    return MiniLMEmbedder()


@pytest.fixture(scope="module")
def scripted(minilm, tmp_path_factory):
    lib, results = build_scripted_library(tmp_path_factory.mktemp("scripted") / "lib", minilm)
    return lib, results


def _adapter(seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"lora.A": torch.randn(8, 64, generator=g), "lora.B": torch.randn(64, 8, generator=g),
            "loc_head.weight": torch.randn(12, 64, generator=g), "critic.bias": torch.randn(1, generator=g)}


def _unit(rng, n, d):
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


# ------------------------------------------------------------------------------------------------- retrieval

def test_retrieve_returns_the_nearest_centroid(tmp_path):
    rng = np.random.default_rng(0)
    lib = SkillLibrary(tmp_path / "lib", "test-only-vectors", dim=16, tau=1e-6)
    for i in range(6):
        lib.insert(_adapter(i), {"task_id": f"t{i}"}, _unit(rng, 4, 16), [f"t{i}"] * 4)
    C = np.stack([e.centroid for e in lib.entries()])
    for _ in range(20):
        q = _unit(rng, 1, 16)[0]
        entry, d = lib.retrieve(q)
        dists = np.linalg.norm(C - q, axis=1)
        assert entry.id == lib.entries()[int(np.argmin(dists))].id
        assert d == pytest.approx(float(dists.min()), abs=1e-6)
        assert [x for _, x in lib.rank(q)] == sorted(dists.tolist())
    first = lib.entries()[0]
    assert np.allclose(first.centroid, lib.load_embeddings(first.id).mean(0))


def test_canonical_instructions_retrieve_their_own_skill(scripted, minilm):
    lib, _ = scripted
    d = FactsDescriber()
    Q = minilm.embed([d.instruction(TaskFacts.from_spec(get_task(t))) for t in CANONICAL_TASK_IDS])
    assert [lib.retrieve(q)[0].task_id for q in Q] == list(CANONICAL_TASK_IDS)
    e, _ = lib.retrieve(Q[3], where={"num_robots": 2})
    assert e.facts["num_robots"] == 2


# ---------------------------------------------------------------------------------------------------- gate

def test_gate_updates_a_duplicate_and_inserts_otherwise(scripted, minilm, tmp_path):
    _, results = scripted
    assert [r.action for r in results] == ["insert"] * 14  # tau never merged two canonical tasks
    assert min(r.distance for r in results[1:]) > DEFAULT_TAU[minilm.name]

    lib = SkillLibrary(tmp_path / "lib", minilm.name)
    assert lib.tau == DEFAULT_TAU[minilm.name]

    def add(tid, seed, adapter_seed):
        spec = get_task(tid)
        sd = describe_skill(plausible_rollouts(spec, 16, seed), 16, FactsDescriber())
        return lib.update_or_insert_texts(minilm, _adapter(adapter_seed), {"task_id": tid, "task": spec.to_dict(),
                                                                          "training": {"seed": adapter_seed}},
                                          sd.texts)

    r1 = add("2d-cuboid-flat", 1, 1)
    r2 = add("2d-cuboid-rough", 2, 2)  # the flat/rough twin: must NOT overwrite the flat skill
    assert (r1.action, r2.action) == ("insert", "insert") and r2.distance > lib.tau and r2.nearest_id == r1.entry_id
    r3 = add("2d-cuboid-flat", 99, 3)  # the same task re-trained and re-described (new motion facts)
    assert r3.action == "update" and r3.entry_id == r1.entry_id and r3.distance < lib.tau
    assert len(lib) == 2
    e = SkillLibrary.open(lib.path).get(r1.entry_id)
    assert e.revision == 2 and [h["action"] for h in e.metadata["history"]] == ["insert", "update"]
    assert e.metadata["history"][1]["replaced_training"] == {"seed": 1}
    assert e.facts == {"num_robots": 2, "shape": "cuboid", "terrain": "flat"}
    assert torch.equal(lib.load_tensors(r1.entry_id)["lora.A"], _adapter(3)["lora.A"])
    assert not (lib.path / "skills" / r1.entry_id / "r0001").exists()  # the replaced revision is gone


def test_tau_lies_between_measured_distances(minilm):
    m = measure_distances(minilm, repeats=2)
    tau = DEFAULT_TAU[minilm.name]
    assert m["redescription"]["max"] < tau < m["between_tasks"]["min"]
    assert m["between_tasks_by_difference"]["terrain"]["min"] == pytest.approx(m["between_tasks"]["min"])


# ------------------------------------------------------------------------------------- atomicity and checksums

_CHILD = textwrap.dedent("""
    import sys, time, torch, numpy as np
    from conquer_rl.library import SkillLibrary
    lib = SkillLibrary.open(sys.argv[1])
    mode = sys.argv[2]
    def hook(stage):
        if mode == stage:
            print("AT", stage, flush=True); time.sleep(60)
    lib._write_hook = hook
    rng = np.random.default_rng(1)
    i = 0
    while True:
        i += 1
        e = rng.normal(size=(4, 8)).astype(np.float32)
        target = lib.entries()[0]
        lib.update(target.id, {"w": torch.full((256, 256), float(i))}, {"task_id": "child%d" % i}, e, ["x"] * 4)
        if mode == "loop" and i == 1:
            print("AT loop", flush=True)
""")


def _kill_child(path, mode, delay=0.0):
    p = subprocess.Popen([sys.executable, "-c", _CHILD, str(path), mode], stdout=subprocess.PIPE, cwd=REPO,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    line = p.stdout.readline().decode()
    assert line.startswith("AT"), line
    time.sleep(delay)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    p.stdout.close()
    assert p.returncode == -signal.SIGKILL


def test_kill_9_during_update_leaves_every_previous_entry(tmp_path):
    rng = np.random.default_rng(0)
    lib = SkillLibrary(tmp_path / "lib", "test-only-vectors", dim=8, tau=0.1)
    before = {}
    for i in range(3):
        e = lib.insert(_adapter(i), {"task_id": f"t{i}"}, _unit(rng, 4, 8), ["d"] * 4)
        before[e.id] = _adapter(i)
    for mode in ("adapter", "descriptor", "files", "index"):  # killed before the index names the new revision
        _kill_child(lib.path, mode)
        again = SkillLibrary.open(lib.path)  # verifies every checksum
        assert sorted(x.id for x in again.entries()) == sorted(before)
        for sid, tensors in before.items():
            got = again.load_tensors(sid)
            assert all(torch.equal(got[k], tensors[k]) for k in tensors), (mode, sid)
    _kill_child(lib.path, "committed")  # killed after the index: the update is complete and loadable
    again = SkillLibrary.open(lib.path)
    first = again.entries()[0]
    assert first.task_id == "child1" and torch.equal(again.load_tensors(first.id)["w"], torch.full((256, 256), 1.0))
    for delay in (0.05, 0.2, 0.5):  # a busy writer killed at arbitrary moments
        _kill_child(lib.path, "loop", delay)
        again = SkillLibrary.open(lib.path)
        assert len(again) == 3
        w = again.load_tensors(again.entries()[0].id)["w"]
        assert torch.equal(w, torch.full_like(w, w.flatten()[0].item()))  # never a mix of two writes
    # the next writer clears half-written revisions
    again.update(first.id, _adapter(7), {"task_id": "clean"}, _unit(rng, 4, 8), ["d"] * 4)
    revs = list((again.path / "skills" / first.id).iterdir())
    assert [r.name for r in revs] == [Path(again.get(first.id).dir).name]


def test_flipped_byte_and_hand_edits_are_reported_by_name(tmp_path):
    rng = np.random.default_rng(0)
    lib = SkillLibrary(tmp_path / "lib", "test-only-vectors", dim=8, tau=0.1)
    e = lib.insert(_adapter(0), {"task_id": "t0"}, _unit(rng, 4, 8), ["d"] * 4)
    lib.insert(_adapter(1), {"task_id": "t1"}, _unit(rng, 4, 8), ["d"] * 4)
    adapter = lib.path / e.dir / "adapter.safetensors"
    raw = bytearray(adapter.read_bytes())
    raw[len(raw) - 5] ^= 0x01
    adapter.write_bytes(bytes(raw))
    with pytest.raises(LibraryCorruptError, match=r"r0001/adapter\.safetensors.*sha256") as ei:
        SkillLibrary.open(lib.path)
    assert ei.value.file == str(adapter)
    loose = SkillLibrary.open(lib.path, verify=False)  # the way out: open unverified, remove the entry
    with pytest.raises(LibraryCorruptError, match="adapter.safetensors"):
        loose.load_tensors(e.id)
    loose.remove(e.id)
    assert [x.task_id for x in SkillLibrary.open(lib.path).entries()] == ["t1"]

    meta = lib.path / SkillLibrary.open(lib.path).entries()[0].dir / "metadata.json"
    meta.write_text(meta.read_text().replace('"t1"', '"t1-edited"'))
    with pytest.raises(LibraryCorruptError, match="metadata.json"):
        SkillLibrary.open(lib.path)
    index = lib.path / "index.json"
    d = json.loads(index.read_text())
    d["tau"] = 5.0
    index.write_text(json.dumps(d))
    with pytest.raises(LibraryCorruptError, match="index.json.*checksum"):
        SkillLibrary.open(lib.path)
    index.write_text("{not json")
    with pytest.raises(LibraryCorruptError, match="index.json.*not valid JSON"):
        SkillLibrary.open(lib.path)


def test_embedders_never_mix(scripted, minilm, tmp_path):
    lib, _ = scripted
    with pytest.raises(EmbedderMismatchError, match="all-MiniLM-L6-v2"):
        SkillLibrary.open(lib.path, embedder_name="Qwen/Qwen3-Embedding-0.6B")
    h = HashEmbedder(384)  # same dim, different space
    with pytest.raises(EmbedderMismatchError, match="test-only-hash-384"):
        lib.update_or_insert_texts(h, _adapter(0), {"task_id": "x"}, ["one robot dog pushes a cube"])
    with pytest.raises(EmbedderMismatchError, match="dim 64"):
        lib.update_or_insert(_adapter(0), {}, np.ones((2, 64), np.float32) / 8, ["a", "b"])
    with pytest.raises(EmbedderMismatchError, match="query has dim 1024"):
        lib.retrieve(np.ones(1024, np.float32))
    assert len(SkillLibrary.open(lib.path)) == 14  # nothing was written
    with pytest.raises(LibraryError, match="no calibrated duplicate gate"):
        SkillLibrary(tmp_path / "new", "some-other-model")
    with pytest.raises(LibraryError, match="not plain JSON"):
        SkillLibrary(tmp_path / "new2", "x", tau=0.1).insert(_adapter(0), {"a": np.float32(1)},
                                                             np.ones((1, 4), np.float32), ["t"])


# ---------------------------------------------------------------------------------------------------- backtest

@pytest.mark.parametrize("qfile", [PROJECT_QUERIES, HELDOUT_QUERIES], ids=["project", "heldout"])
def test_backtest_self_retrieval(scripted, minilm, qfile):
    lib, _ = scripted
    queries = load_queries(qfile)
    assert len(queries) == 42 and {t for t, _ in queries} == set(CANONICAL_TASK_IDS)
    assert all(sum(t == x for x, _ in queries) == 3 for t in CANONICAL_TASK_IDS)
    rep = run_backtest(lib, minilm, qfile)
    assert rep.total == 42
    assert rep.hits("facts") >= 41, rep.misses("facts")
    if qfile == PROJECT_QUERIES:
        assert rep.hits("embedding") >= 41, rep.misses("embedding")
    for m in rep.misses("embedding"):  # SR slots exist and stay empty until trained skills are evaluated
        assert m["retrieved_task"] != m["task_id"] and m["sr_own"] is None and m["sr_retrieved_on_target"] is None
    d = rep.to_dict()
    assert d["hits"] == rep.hits("embedding") and d["facts_hits"] == rep.hits("facts") and d["total"] == 42


def test_backtest_sr_slots_and_bad_query_files(scripted, minilm, tmp_path):
    lib, _ = scripted
    q = [("1d-cuboid-rough", "a robot pushes something"), ("2d-tri-flat", "Two robot dogs push a triangular prism")]
    rep = run_backtest(lib, minilm, q, sr_lookup=lambda src, tgt: 0.5 if src != tgt else 0.9)
    for m in rep.misses("embedding"):
        assert m["sr_own"] == 0.9 and m["sr_retrieved_on_target"] == 0.5
    bad = tmp_path / "q.tsv"
    bad.write_text("1d-cube-flat  no tab here\n")
    with pytest.raises(BacktestError, match=r"q.tsv:1: expected 'task_id<TAB>query'"):
        load_queries(bad)
    bad.write_text("9d-cube-flat\tnine robots\n")
    with pytest.raises(BacktestError, match="unknown task id '9d-cube-flat'"):
        load_queries(bad)


def test_backtest_routes_canonical_queries_to_point_twins(minilm, tmp_path):
    """A library of point-twin skills (a CPU stream's) answers the canonical query files: a hit is an entry of the
    query's task or of its twin, and `sr_lookup` is asked under the library's own task ids."""
    from conquer_sim.tasks import canonical_twin

    twins = ["1d-cube-flat-point-mini", "1d-cube-rough-point-mini", "2d-tri-flat-point-mini"]
    assert [canonical_twin(t) for t in twins] == ["1d-cube-flat", "1d-cube-rough", "2d-tri-flat"]
    assert canonical_twin("1d-cube-flat") == "1d-cube-flat" and canonical_twin("9x-point") == "9x-point"
    lib, _ = build_scripted_library(tmp_path / "lib", minilm, task_ids=twins, K=4)
    queries = [(canonical_twin(t), get_task(t).instruction) for t in twins]
    asked = []
    rep = run_backtest(lib, minilm, queries + [("1d-cube-flat", "a robot pushes something across rough ground")],
                       sr_lookup=lambda src, tgt: asked.append((src, tgt)) or 0.25)
    assert rep.total == 4 and rep.hits("embedding") >= 3
    assert all(r.embedding_hit for r in rep.results[:3])
    assert rep.misses("embedding") and {x for pair in asked for x in pair} <= set(twins)
    with pytest.raises(BacktestError, match="no skill for tasks"):
        run_backtest(lib, minilm, [("3d-tri-rough", "three robots push a prism over rough ground")])


def test_cli_list_show_retrieve_backtest(scripted, capsys):
    from conquer_rl.library_cli import main

    lib, _ = scripted
    assert main(["library", "--library", str(lib.path), "list", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [e["task_id"] for e in listed["entries"]] == list(CANONICAL_TASK_IDS) and listed["dim"] == 384
    assert main(["library", "--library", str(lib.path), "retrieve", "Three robot dogs on rough terrain surround and "
                 "push a yellow cuboid box toward the goal.", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["task_id"] == "3d-cuboid-rough" and got["distance"] == pytest.approx(got["ranking"][0]["distance"])
    assert main(["library", "--library", str(lib.path), "show", "s0002"]) == 0
    out = capsys.readouterr().out
    assert "1d-cube-rough" in out and out.count("One robot dog on rough terrain pushes") == 16
    assert main(["library", "--library", str(lib.path), "backtest", "--queries", str(HELDOUT_QUERIES), "--json"]) == 0
    bt = json.loads(capsys.readouterr().out)
    assert bt["total"] == 42 and bt["facts_hits"] >= 41 and len(bt["misses"]) == 42 - bt["hits"]
    assert main(["library", "--library", str(lib.path), "show", "nope"]) == 2
    assert "no skill 'nope'" in capsys.readouterr().err
    assert main(["library", "--library", str(lib.path / "missing"), "list"]) == 2
    assert "no skill library at" in capsys.readouterr().err
