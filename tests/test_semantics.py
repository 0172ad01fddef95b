"""Semantic descriptor interface: normalisation, fact parsing, prompts, describers (incl. a fake VLM endpoint),
and the MiniLM embedder (loaded once per process; the model cache is shared with test_library.py)."""

from __future__ import annotations

import base64
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from conquer_rl.semantics import prompts
from conquer_rl.semantics.describer import (DescriberError, FactsDescriber, RolloutFacts, TaskFacts, VLMDescriber,
                                            describe_skill, parse_tagged, word_count)
from conquer_rl.semantics.embedder import EmbedderError, HashEmbedder, MiniLMEmbedder, Qwen3Embedder, get_embedder
from conquer_rl.semantics.text import normalize_text, parse_task_facts
from conquer_sim.tasks import CANONICAL_TASK_IDS, get_task

PNG = b"\x89PNG\r\n\x1a\n" + b"\x00\x00\x00\rIHDR" + bytes(range(40))


@pytest.fixture(scope="module")
def minilm():
    e = MiniLMEmbedder()
    e.embed(["warm up"])
    return e


# ---------------------------------------------------------------------------------------------------------- text

def test_normalize_text_case_punctuation_whitespace():
    assert normalize_text("  Two Robot-Dogs,\tpush  the BOX 2.5 m!  ") == "two robot dogs push the box 2.5 m"
    assert normalize_text("triangular-prism box.") == "triangular prism box"
    assert normalize_text("end of sentence. Next") == "end of sentence next"
    with pytest.raises(TypeError, match="needs a str"):
        normalize_text(3)


@pytest.mark.parametrize("text,expected", [
    ("Three robot dogs on rough terrain surround and push a yellow triangular-prism box toward the goal.",
     {"num_robots": 3, "shape": "tri_prism", "terrain": "rough"}),
    ("A single quadruped nudges the cube over level ground", {"num_robots": 1, "shape": "cube", "terrain": "flat"}),
    ("Two legged robots slide a three-sided prism across bumpy ground",
     {"num_robots": 2, "shape": "tri_prism", "terrain": "rough"}),
    ("push the box to the goal", {}),
    ("a robot dog pushes a rectangular crate on uneven ground", {"num_robots": 1, "shape": "cuboid",
                                                                 "terrain": "rough"}),
])
def test_parse_task_facts(text, expected):
    assert parse_task_facts(text) == expected


# ------------------------------------------------------------------------------------------------------- prompts

def test_prompts_are_the_papers_templates():
    assert prompts.RETRIEVE_PROMPT.startswith("Given robot-pushing image(s) and a task instruction, write one short "
                                              "retrieval instruction")
    assert "This is a pre-execution instruction, so do not describe rollout outcomes such as sliding, tilting, or " \
           "no clear motion." in prompts.RETRIEVE_PROMPT
    assert prompts.RETRIEVE_PROMPT.endswith("Return [instruction] followed by one semi-formal sentence with at most "
                                            "22 words.")
    assert prompts.UPDATE_PROMPT.startswith("Review one timestep from a robot-dog object-pushing rollout.")
    assert "use the top bird's-eye view for the number of distinct robot bodies and the contact layout" \
        in prompts.UPDATE_PROMPT
    assert prompts.UPDATE_PROMPT.endswith("Return [description] followed by one semi-formal sentence with at most "
                                          "22 words.")


# ---------------------------------------------------------------------------------------------------- describers

def test_facts_instruction_reproduces_the_papers_table():
    d = FactsDescriber()
    for tid in CANONICAL_TASK_IDS:
        spec = get_task(tid)  # its instruction is the paper's table, word for word
        assert d.instruction(TaskFacts.from_spec(spec)) == spec.instruction


def test_facts_descriptions_state_the_slots_within_22_words():
    d = FactsDescriber()
    for tid in CANONICAL_TASK_IDS:
        spec = get_task(tid)
        for success in (True, False):
            for turn in (0.0, 0.4, 1.2):
                r = RolloutFacts.from_spec(spec, displacement=2.6, heading_change=turn, final_distance=0.7,
                                           success=success)
                text = d.describe(r)
                assert word_count(text) <= prompts.MAX_WORDS, text
                assert parse_task_facts(text) == {"num_robots": spec.num_robots, "shape": spec.object.shape,
                                                  "terrain": spec.terrain.kind}, text
                assert text == d.describe(r)  # deterministic
    r = RolloutFacts.from_spec(get_task("2d-tri-rough"), displacement=2.44, heading_change=-0.3,
                               final_distance=0.1, success=True)
    assert d.describe(r) == ("Two robot dogs on rough terrain push a yellow triangular-prism box 2.4 m toward the "
                             "goal, turning it slightly.")


def test_rollout_facts_reject_bad_values():
    with pytest.raises(DescriberError, match="terrain='icy'"):
        RolloutFacts(1, "icy", "cube", (1, 1, 1), 5, 1.0, 0.0, 0.1, True)
    with pytest.raises(DescriberError, match="displacement=-1"):
        RolloutFacts(1, "flat", "cube", (1, 1, 1), 5, -1.0, 0.0, 0.1, True)


def test_describe_skill_uses_successes_and_falls_back_to_best():
    spec = get_task("1d-cube-flat")
    rolls = [RolloutFacts.from_spec(spec, displacement=3.0, heading_change=0.0, final_distance=0.05 + i / 10,
                                    success=(i % 4 == 0)) for i in range(20)]
    full = describe_skill(rolls * 4, K=16, describer=FactsDescriber())  # 20 successes among 80
    assert not full.fell_back and len(full.texts) == 16
    assert all((rolls * 4)[i].success for i in full.rollout_indices)
    part = describe_skill(rolls, K=16, describer=FactsDescriber())  # 5 successes
    assert part.fell_back and part.num_successful == 5 and len(part.texts) == 16
    chosen = [rolls[i] for i in part.rollout_indices]
    assert all(r.success for r in chosen[:5]) and not any(r.success for r in chosen[5:])
    assert [r.final_distance for r in chosen[5:]] == sorted(r.final_distance for r in chosen[5:])
    assert "only 5 of 20" in part.note and part.to_dict()["fell_back"] is True
    with pytest.raises(DescriberError, match="no rollouts"):
        describe_skill([], describer=FactsDescriber())


# ------------------------------------------------------------------------------------------- VLM, fake endpoint

class _FakeVLM(BaseHTTPRequestHandler):
    requests: list = []
    mode = "ok"

    def log_message(self, *a):
        pass

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).requests.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
        if self.mode == "500":
            self.send_response(500)
            self.end_headers()
            self.wfile.write(b"boom")
            return
        if self.mode == "slow":
            time.sleep(2.0)
        system = body["messages"][0]["content"]
        if self.mode == "untagged":
            answer = "Two dogs push a box."
        elif system == prompts.UPDATE_PROMPT:
            answer = "Sure.\n[description] Two robot dogs on rough terrain push a yellow cuboid box toward the goal."
        else:
            answer = "[instruction]: Two robot dogs on rough terrain push a yellow cuboid box toward the goal."
        out = json.dumps({"choices": [{"message": {"role": "assistant", "content": answer}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)


@pytest.fixture
def fake_vlm(monkeypatch):
    _FakeVLM.requests = []
    _FakeVLM.mode = "ok"
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _FakeVLM)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    monkeypatch.setenv("CONQUER_VLM_BASE_URL", f"http://127.0.0.1:{srv.server_address[1]}/v1")
    monkeypatch.setenv("CONQUER_VLM_MODEL", "fake-vlm")
    monkeypatch.setenv("CONQUER_VLM_API_KEY", "sk-test")
    yield _FakeVLM
    srv.shutdown()
    srv.server_close()


def test_vlm_describer_round_trip(fake_vlm):
    vlm = VLMDescriber()
    spec = get_task("2d-cuboid-rough")
    views = {"side oblique view": PNG, "top bird's-eye view": PNG[:-1] + b"\x01"}
    r = RolloutFacts.from_spec(spec, displacement=2.0, heading_change=0.1, final_distance=0.1, success=True,
                               views=views)
    text = vlm.describe(r)
    assert text == "Two robot dogs on rough terrain push a yellow cuboid box toward the goal."
    req = fake_vlm.requests[-1]
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer sk-test"
    body = req["body"]
    assert body["model"] == "fake-vlm" and body["temperature"] == 0.0
    system, user = body["messages"]
    assert system == {"role": "system", "content": prompts.UPDATE_PROMPT} and user["role"] == "user"
    parts = user["content"]
    assert parts[0]["type"] == "text" and "side oblique view" in parts[0]["text"]
    imgs = [p["image_url"]["url"] for p in parts[1:]]
    assert len(imgs) == 2 and all(u.startswith("data:image/png;base64,") for u in imgs)
    assert base64.b64decode(imgs[1].split(",", 1)[1]) == views["top bird's-eye view"]

    inst = vlm.instruction(TaskFacts.from_spec(spec), spec.instruction, views={"pre-execution": PNG})
    assert inst == "Two robot dogs on rough terrain push a yellow cuboid box toward the goal."
    body = fake_vlm.requests[-1]["body"]
    assert body["messages"][0]["content"] == prompts.RETRIEVE_PROMPT
    assert spec.instruction in body["messages"][1]["content"][0]["text"]
    assert "20 kg" in body["messages"][1]["content"][0]["text"]

    sd = describe_skill([r] * 3, K=2, describer=vlm)
    assert sd.texts == [text, text] and sd.describer == "vlm:fake-vlm"


def test_vlm_describer_errors(fake_vlm, monkeypatch):
    spec = get_task("1d-cube-flat")
    r = RolloutFacts.from_spec(spec, displacement=2.0, heading_change=0.1, final_distance=0.1, success=True,
                               views={"side oblique view": PNG})
    fake_vlm.mode = "500"
    with pytest.raises(DescriberError, match="HTTP 500"):
        VLMDescriber(retries=0).describe(r)
    fake_vlm.mode = "untagged"
    with pytest.raises(DescriberError, match=r"no \[description\] marker"):
        VLMDescriber().describe(r)
    fake_vlm.mode = "slow"
    with pytest.raises(DescriberError, match="CONQUER_VLM_TIMEOUT"):
        VLMDescriber(timeout=0.3, retries=0).describe(r)
    with pytest.raises(DescriberError, match="not PNG bytes"):
        VLMDescriber().describe(RolloutFacts.from_spec(spec, displacement=2.0, heading_change=0.1,
                                                       final_distance=0.1, success=True, views={"v": b"GIF89a"}))
    with pytest.raises(DescriberError, match="needs rendered views"):
        VLMDescriber().describe(RolloutFacts.from_spec(spec, displacement=2.0, heading_change=0.1,
                                                       final_distance=0.1, success=True))
    monkeypatch.delenv("CONQUER_VLM_BASE_URL")
    with pytest.raises(DescriberError, match="CONQUER_VLM_BASE_URL"):
        VLMDescriber()
    assert parse_tagged("**[Description]** One robot dog pushes a cube.", "description") == \
        "One robot dog pushes a cube."


# ----------------------------------------------------------------------------------------------------- embedders

def test_minilm_embeds_unit_norm_batched_and_normalised(minilm):
    texts = ["One robot dog on flat terrain pushes a yellow cube box toward the goal.",
             "one robot dog on flat terrain pushes a yellow cube box toward the goal",
             "Three robot dogs on rough terrain surround and push a yellow triangular-prism box toward the goal."]
    E = minilm.embed(texts)
    assert E.shape == (3, 384) and E.dtype == np.float32 and minilm.dim == 384
    assert np.allclose(np.linalg.norm(E, axis=1), 1.0, atol=1e-5)
    assert np.linalg.norm(E[0] - E[1]) < 1e-5  # punctuation and case are normalised away
    assert np.linalg.norm(E[0] - E[2]) > 0.3
    single = np.concatenate([minilm.embed([t]) for t in texts])
    assert np.allclose(single, E, atol=1e-5)  # batching changes nothing
    assert minilm.embed([]).shape == (0, 384)
    with pytest.raises(TypeError, match="list of strings"):
        minilm.embed("one string")
    assert MiniLMEmbedder()._load() is minilm._load()  # the model is cached per process


def test_qwen3_needs_a_local_path(monkeypatch, tmp_path):
    monkeypatch.delenv("CONQUER_QWEN3_PATH", raising=False)
    with pytest.raises(EmbedderError, match="CONQUER_QWEN3_PATH"):
        Qwen3Embedder()
    monkeypatch.setenv("CONQUER_QWEN3_PATH", str(tmp_path / "nowhere"))
    with pytest.raises(EmbedderError, match="nowhere"):
        get_embedder("qwen3")
    with pytest.raises(EmbedderError, match="unknown embedder 'bert'"):
        get_embedder("bert")


def test_hash_embedder_is_labelled_test_only():
    h = HashEmbedder(32)
    assert h.name.startswith("test-only")
    E = h.embed(["a b", "A B.", "c"])
    assert E.shape == (3, 32) and np.allclose(E[0], E[1]) and np.allclose(np.linalg.norm(E, axis=1), 1)
