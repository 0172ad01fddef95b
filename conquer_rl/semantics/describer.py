"""Describers: task / rollout facts or rendered views -> the paper's one-sentence semantic text.

* `FactsDescriber` (no VLM configured): deterministic sentences from facts, in the paper's forms:
  the pre-execution ``[instruction]`` ("Two robot dogs on flat terrain push a yellow cuboid box toward the goal.")
  and the post-adapt ``[description]`` of one rollout, which adds the observed motion
  ("... push a yellow cuboid box 2.4 m toward the goal, turning it slightly."). At most 22 words each.
* `VLMDescriber`: sends PNG views and the paper's prompts (`prompts.py`) to an OpenAI-compatible
  ``/chat/completions`` endpoint (standard library only) and parses the ``[instruction]`` / ``[description]``
  answer. Configured by ``CONQUER_VLM_BASE_URL`` (e.g. ``http://localhost:8000/v1``), ``CONQUER_VLM_MODEL`` and
  optionally ``CONQUER_VLM_API_KEY`` / ``CONQUER_VLM_TIMEOUT`` (s).
* `describe_skill(rollouts, K=16)`: K descriptions from successful rollouts, falling back to the best rollouts
  (success first, then the smallest final distance) when fewer than K succeeded, and saying so.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import os
import re
import socket
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from typing import Protocol, Sequence

from . import prompts
from .text import strip_tag

SHAPES = ("cube", "cuboid", "tri_prism")
TERRAINS = ("flat", "rough")
SHAPE_WORDS = {"cube": "cube", "cuboid": "cuboid", "tri_prism": "triangular-prism"}
COUNT_WORDS = {1: "One", 2: "Two", 3: "Three", 4: "Four"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class DescriberError(RuntimeError):
    """A describer cannot produce text (bad facts, unconfigured or failing VLM); the message says the fix."""


def _check_common(num_robots, terrain, shape, size, mass) -> None:
    if not (isinstance(num_robots, int) and 1 <= num_robots <= 4):
        raise DescriberError(f"num_robots={num_robots!r}: must be an int in 1..4")
    if terrain not in TERRAINS:
        raise DescriberError(f"terrain={terrain!r}: use one of {TERRAINS}")
    if shape not in SHAPES:
        raise DescriberError(f"shape={shape!r}: use one of {SHAPES}")
    if len(size) != 3 or not all(math.isfinite(s) and s > 0 for s in size):
        raise DescriberError(f"size={size!r}: needs three positive lengths (L, W, H) in m")
    if not (math.isfinite(mass) and mass > 0):
        raise DescriberError(f"mass={mass!r}: must be a positive mass in kg")


@dataclass(frozen=True)
class TaskFacts:
    """What is known before execution: team, terrain and object."""

    num_robots: int
    terrain: str
    """'flat' or 'rough'."""
    shape: str
    """'cube', 'cuboid' or 'tri_prism'."""
    size: tuple[float, float, float]
    """Object L x W x H (m)."""
    mass: float
    """Object mass (kg)."""
    color: str = "yellow"

    def __post_init__(self):
        object.__setattr__(self, "size", tuple(float(s) for s in self.size))
        object.__setattr__(self, "mass", float(self.mass))
        _check_common(self.num_robots, self.terrain, self.shape, self.size, self.mass)

    @staticmethod
    def from_spec(spec) -> "TaskFacts":
        """From a `conquer_sim.tasks.TaskSpec` (read by attribute; nothing is imported)."""
        return TaskFacts(spec.num_robots, spec.terrain.kind, spec.object.shape, tuple(spec.object.size),
                         spec.object.mass)

    def as_text(self) -> str:
        """The facts as a line for a VLM's user message."""
        L, W, H = self.size
        return (f"robots: {self.num_robots}; terrain: {self.terrain}; object: {self.color} "
                f"{SHAPE_WORDS[self.shape]} box {L:g} x {W:g} x {H:g} m, {self.mass:g} kg")


@dataclass(frozen=True)
class RolloutFacts:
    """What one evaluated rollout of a skill showed (task facts + observed motion)."""

    num_robots: int
    terrain: str
    shape: str
    size: tuple[float, float, float]
    mass: float
    displacement: float
    """Planar displacement of the object's centre from its start (m)."""
    heading_change: float
    """Object yaw change over the rollout (rad, signed)."""
    final_distance: float
    """Planar distance from the object's centre to the target at the end (m)."""
    success: bool
    """The task's maintained-success rule held."""
    tilt: float = 0.0
    """Largest object tilt from upright during the rollout (rad)."""
    duration_s: float | None = None
    """Time to success, or the episode length (s)."""
    episode_return: float | None = None
    color: str = "yellow"
    views: dict | None = field(default=None, compare=False, repr=False)
    """Optional rendered PNG bytes by view name (for `VLMDescriber`)."""

    def __post_init__(self):
        object.__setattr__(self, "size", tuple(float(s) for s in self.size))
        object.__setattr__(self, "mass", float(self.mass))
        _check_common(self.num_robots, self.terrain, self.shape, self.size, self.mass)
        for name in ("displacement", "final_distance", "tilt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise DescriberError(f"RolloutFacts.{name}={v!r}: must be a finite value >= 0")
        if not (isinstance(self.heading_change, (int, float)) and math.isfinite(self.heading_change)):
            raise DescriberError(f"RolloutFacts.heading_change={self.heading_change!r}: must be finite (rad)")

    @property
    def task(self) -> TaskFacts:
        return TaskFacts(self.num_robots, self.terrain, self.shape, self.size, self.mass, self.color)

    @staticmethod
    def from_spec(spec, **motion) -> "RolloutFacts":
        t = TaskFacts.from_spec(spec)
        return RolloutFacts(t.num_robots, t.terrain, t.shape, t.size, t.mass, **motion)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("views")
        return d


def rollout_rank_key(r: RolloutFacts):
    """Best first: successes, then the smallest final distance, then the largest displacement."""
    return (not r.success, r.final_distance, -r.displacement)


def word_count(sentence: str) -> int:
    return len(sentence.split())


class Describer(Protocol):
    def instruction(self, task: TaskFacts, instruction: str | None = None, views: dict | None = None) -> str: ...

    def describe(self, rollout: RolloutFacts) -> str: ...


class FactsDescriber:
    """Deterministic paper-form sentences from facts (used when no VLM is configured)."""

    name = "facts-v1"

    @staticmethod
    def _subject(task) -> tuple[str, str]:
        n = task.num_robots
        dogs = "robot dog" if n == 1 else "robot dogs"
        verb = "pushes" if n == 1 else ("surround and push" if n >= 3 else "push")
        return f"{COUNT_WORDS[n]} {dogs} on {task.terrain} terrain", verb

    def instruction(self, task: TaskFacts, instruction: str | None = None, views: dict | None = None) -> str:
        """The pre-execution ``[instruction]`` sentence (the paper's table pattern), without the tag."""
        subject, verb = self._subject(task)
        return f"{subject} {verb} a {task.color} {SHAPE_WORDS[task.shape]} box toward the goal."

    def describe(self, rollout: RolloutFacts) -> str:
        """The post-adapt ``[description]`` of one rollout: the instruction form plus the observed motion."""
        subject, verb = self._subject(rollout)
        base = f"{subject} {verb} a {rollout.color} {SHAPE_WORDS[rollout.shape]} box"
        d = rollout.displacement
        if d < 0.15:
            return f"{base} but it barely moves toward the goal."
        turn = abs(rollout.heading_change)
        if rollout.tilt > 0.35:
            motion = "tipping it"
        elif turn < 0.15:
            motion = "keeping its heading"
        elif turn < 0.6:
            motion = "turning it slightly"
        else:
            motion = "rotating it strongly"
        if not rollout.success:
            motion = f"stopping {rollout.final_distance:.1f} m short"
        text = f"{base} {d:.1f} m toward the goal, {motion}."
        assert word_count(text) <= prompts.MAX_WORDS, text
        return text


def parse_tagged(content: str, tag: str) -> str:
    """The sentence after ``[tag]`` in a model answer (first non-empty line after the tag)."""
    m = re.search(r"\[\s*" + re.escape(tag) + r"\s*\]\s*:?", content, flags=re.IGNORECASE)
    if not m:
        raise DescriberError(f"the VLM answer has no [{tag}] marker: {content[:200]!r}; the model must follow the "
                             f"prompt's 'Return [{tag}] followed by one sentence' (try a stronger model or "
                             "temperature 0)")
    rest = content[m.end():].strip()
    line = next((ln.strip() for ln in rest.splitlines() if ln.strip()), "")
    line = strip_tag(line.strip("*` \"'"), tag).strip()
    if not line:
        raise DescriberError(f"the VLM answer has an empty [{tag}] sentence: {content[:200]!r}")
    return line


def png_data_url(png: bytes, where: str = "image") -> str:
    if not isinstance(png, (bytes, bytearray)) or not bytes(png[:8]) == PNG_MAGIC:
        raise DescriberError(f"{where} is not PNG bytes (it must start with the PNG signature); render views with "
                             "conquer_sim.render and pass the file's bytes")
    return "data:image/png;base64," + base64.b64encode(bytes(png)).decode("ascii")


class VLMDescriber:
    """OpenAI-compatible chat-completions client (urllib only) for the paper's two prompt stages."""

    name = "vlm"

    def __init__(self, base_url: str | None = None, model: str | None = None, api_key: str | None = None,
                 timeout: float | None = None, max_tokens: int = 120, temperature: float = 0.0, retries: int = 1):
        self.base_url = (base_url or os.environ.get("CONQUER_VLM_BASE_URL") or "").rstrip("/")
        self.model = model or os.environ.get("CONQUER_VLM_MODEL") or ""
        self.api_key = api_key if api_key is not None else os.environ.get("CONQUER_VLM_API_KEY", "")
        self.timeout = float(timeout if timeout is not None else os.environ.get("CONQUER_VLM_TIMEOUT", 60))
        self.max_tokens, self.temperature, self.retries = max_tokens, temperature, retries
        if not self.base_url:
            raise DescriberError("no VLM endpoint: set CONQUER_VLM_BASE_URL (e.g. http://localhost:8000/v1, an "
                                 "OpenAI-compatible server) or use FactsDescriber")
        if not re.match(r"^https?://", self.base_url):
            raise DescriberError(f"CONQUER_VLM_BASE_URL={self.base_url!r}: must start with http:// or https://")
        if not self.model:
            raise DescriberError("no VLM model: set CONQUER_VLM_MODEL to the model name the endpoint serves")
        self.name = f"vlm:{self.model}"

    @staticmethod
    def configured() -> bool:
        return bool(os.environ.get("CONQUER_VLM_BASE_URL") and os.environ.get("CONQUER_VLM_MODEL"))

    @property
    def url(self) -> str:
        return self.base_url + "/chat/completions"

    def _chat(self, system: str, user_text: str, images: Sequence[bytes]) -> str:
        content = [{"type": "text", "text": user_text}]
        content += [{"type": "image_url", "image_url": {"url": png_data_url(img, f"view {i}")}}
                    for i, img in enumerate(images)]
        body = {"model": self.model, "messages": [{"role": "system", "content": system},
                                                  {"role": "user", "content": content}],
                "max_tokens": self.max_tokens, "temperature": self.temperature}
        data = json.dumps(body).encode()
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        last = None
        for _attempt in range(self.retries + 1):
            req = urllib.request.Request(self.url, data=data, headers=headers, method="POST")
            try:
                with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                    payload = json.loads(resp.read().decode())
                break
            except urllib.error.HTTPError as e:
                detail = e.read()[:300].decode(errors="replace")
                last = DescriberError(f"VLM endpoint {self.url} answered HTTP {e.code}: {detail}; check "
                                      "CONQUER_VLM_MODEL / CONQUER_VLM_API_KEY")
                if e.code < 500:
                    raise last from None
            except (urllib.error.URLError, socket.timeout, TimeoutError, ConnectionError) as e:
                last = DescriberError(f"VLM endpoint {self.url} unreachable or too slow ({e}); check "
                                      f"CONQUER_VLM_BASE_URL or raise CONQUER_VLM_TIMEOUT (now {self.timeout:g} s)")
            except json.JSONDecodeError as e:
                raise DescriberError(f"VLM endpoint {self.url} did not answer JSON ({e})") from None
        else:
            raise last
        try:
            return payload["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise DescriberError(f"VLM endpoint {self.url} answered without choices[0].message.content: "
                                 f"{str(payload)[:200]}") from None

    def instruction(self, task: TaskFacts, instruction: str | None = None, views: dict | None = None) -> str:
        """Retrieve (pre-adapt) stage: pre-execution views + task instruction -> ``[instruction]`` sentence."""
        instruction = instruction or FactsDescriber().instruction(task)
        images = list((views or {}).values())
        answer = self._chat(prompts.RETRIEVE_PROMPT, prompts.retrieve_user_text(instruction, task.as_text()), images)
        return parse_tagged(answer, prompts.INSTRUCTION_TAG)

    def describe(self, rollout: RolloutFacts) -> str:
        """Update (post-adapt) stage: one timestep's views -> ``[description]`` sentence."""
        if not rollout.views:
            raise DescriberError("VLMDescriber.describe needs rendered views: RolloutFacts.views = "
                                 "{'side oblique view': png_bytes, \"top bird's-eye view\": png_bytes}")
        names = list(rollout.views)
        answer = self._chat(prompts.UPDATE_PROMPT, prompts.update_user_text(names), [rollout.views[n] for n in names])
        return parse_tagged(answer, prompts.DESCRIPTION_TAG)


def default_describer() -> Describer:
    """`VLMDescriber` when CONQUER_VLM_BASE_URL and CONQUER_VLM_MODEL are set, else `FactsDescriber`."""
    return VLMDescriber() if VLMDescriber.configured() else FactsDescriber()


@dataclass
class SkillDescriptions:
    texts: list[str]
    rollout_indices: list[int]
    """Which input rollouts were described, in order."""
    num_rollouts: int
    num_successful: int
    fell_back: bool
    """True when fewer than K rollouts succeeded and the best unsuccessful ones filled the rest."""
    describer: str
    note: str

    def to_dict(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "texts"}


def describe_skill(rollouts: Sequence[RolloutFacts], K: int = 16, describer: Describer | None = None
                   ) -> SkillDescriptions:
    """K descriptions of a skill: successful rollouts first (input order), the best others when fewer succeed."""
    if not rollouts:
        raise DescriberError("describe_skill got no rollouts; evaluate the skill for at least one episode")
    if not (isinstance(K, int) and K >= 1):
        raise DescriberError(f"K={K!r}: must be an int >= 1 (the paper uses 16)")
    describer = describer or default_describer()
    succ = [i for i, r in enumerate(rollouts) if r.success]
    if len(succ) >= K:
        chosen, fell_back = succ[:K], False
        note = f"{K} of {len(succ)} successful rollouts"
    else:
        order = sorted(range(len(rollouts)), key=lambda i: rollout_rank_key(rollouts[i]))
        chosen, fell_back = order[:K], True
        note = (f"only {len(succ)} of {len(rollouts)} rollouts succeeded (< K={K}); used the "
                f"{len(chosen)} best (success first, then smallest final distance)")
    texts = [describer.describe(rollouts[i]) for i in chosen]
    return SkillDescriptions(texts, chosen, len(rollouts), len(succ), fell_back, getattr(describer, "name", "?"), note)
