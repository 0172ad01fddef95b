"""The paper's semantic-access backtest (appendix "Semantic-Access Backtest") and the tau calibration.

Three English pre-execution queries per canonical task (42) are embedded and routed to the stored skill centroids.
A query is a hit when its nearest centroid belongs to the query's own task. Two routings are reported:

* ``embedding``: ``argmin_i ||E(query) - c_i||`` over all entries (the paper's rule);
* ``facts``: the same argmin restricted to entries whose facts (robot count, shape, terrain) agree with the facts
  `parse_task_facts` reads from the query (slots the query does not settle do not restrict; no agreeing entry
  falls back to all entries).

For each miss the report has slots for the SR of the retrieved skill on the target task and the target's own SR
(the paper's comparison); they stay None until trained skills and an evaluator are given (`sr_lookup`).

Until trained Go2 skills exist, `build_scripted_library` fills a library from `FactsDescriber` descriptions of
plausible rollouts of the 14 tasks (K=16 each, varied motion facts); its adapters are 1-element placeholders.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

QUERY_DIR = Path(__file__).parent / "semantics" / "queries"
PROJECT_QUERIES = QUERY_DIR / "project.tsv"
HELDOUT_QUERIES = QUERY_DIR / "heldout.tsv"


class BacktestError(ValueError):
    """Bad query file or library for the backtest; the message names the line or entry."""


def load_queries(path: str | os.PathLike) -> list[tuple[str, str]]:
    """``task_id<TAB>query`` lines ('#' comments and blank lines skipped); task ids must be registered tasks."""
    from conquer_sim.tasks import get_task

    path = Path(path)
    if not path.is_file():
        raise BacktestError(f"queries file {str(path)!r} does not exist; pass a task_id<TAB>query file "
                            f"(the project's: {PROJECT_QUERIES})")
    out = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split("\t")
        if len(parts) != 2 or not parts[0].strip() or not parts[1].strip():
            raise BacktestError(f"{path}:{n}: expected 'task_id<TAB>query', got {line!r}")
        tid = parts[0].strip()
        try:
            get_task(tid)
        except KeyError as e:
            raise BacktestError(f"{path}:{n}: {e.args[0]}") from None
        out.append((tid, parts[1].strip()))
    if not out:
        raise BacktestError(f"{path} holds no queries")
    return out


# ----------------------------------------------------------------------------------------------------------
# A library from scripted (plausible) rollouts of the canonical tasks
# ----------------------------------------------------------------------------------------------------------

def plausible_rollouts(spec, n: int = 16, seed: int = 0, success_rate: float = 1.0):
    """`RolloutFacts` of a competent push-to-goal skill on `spec`: displacement from the task's target sampler,
    random heading change and end error (successes end within the 0.2 m tolerance)."""
    from .semantics.describer import RolloutFacts

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        if spec.target.kind == "ring":
            disp = spec.target.radius + rng.normal(0.0, 0.15)
        else:
            h = spec.target.half_range
            disp = float(np.hypot(*rng.uniform(-h, h, size=2)))
        success = bool(rng.random() < success_rate)
        final = float(rng.uniform(0.02, 0.18)) if success else float(rng.uniform(0.3, 1.5))
        out.append(RolloutFacts.from_spec(
            spec, displacement=max(0.3, float(disp)), heading_change=float(rng.normal(0.0, 0.4)),
            final_distance=final, success=success, tilt=float(abs(rng.normal(0.0, 0.05))),
            duration_s=float(rng.uniform(6.0, 18.0))))
    return out


def scripted_metadata(spec, descriptions) -> dict:
    return {"task_id": spec.task_id, "task": spec.to_dict(), "num_robots": spec.num_robots,
            "shape": spec.object.shape, "terrain": spec.terrain.kind, "team_size": spec.num_robots,
            "training": {"source": "scripted plausible rollouts (no trained policy)"}, "backbone_hash": None,
            "parent_skill": None, "descriptions": descriptions.to_dict(), "scripted": True}


def build_scripted_library(path, embedder, task_ids=None, K: int = 16, seed: int = 0, tau: float | None = None):
    """A library with one entry per task, descriptors from `FactsDescriber` texts of `plausible_rollouts`.

    Entries go through the duplicate gate (`update_or_insert`); returns (library, [UpdateResult ...]) so callers
    can check that no two tasks were merged.
    """
    import torch

    from conquer_sim.tasks import CANONICAL_TASK_IDS, get_task

    from .library import SkillLibrary
    from .semantics.describer import FactsDescriber, describe_skill

    task_ids = list(task_ids or CANONICAL_TASK_IDS)
    lib = SkillLibrary(path, embedder.name, dim=embedder.dim, tau=tau)
    specs = [get_task(t) for t in task_ids]
    descs = [describe_skill(plausible_rollouts(s, K, seed + 1000 * i), K, FactsDescriber())
             for i, s in enumerate(specs)]
    emb = embedder.embed([t for d in descs for t in d.texts])
    results = []
    for i, (s, d) in enumerate(zip(specs, descs)):
        results.append(lib.update_or_insert({"placeholder": torch.zeros(1)}, scripted_metadata(s, d),
                                            emb[i * K:(i + 1) * K], d.texts, tau))
    return lib, results


# ----------------------------------------------------------------------------------------------------------
# Backtest
# ----------------------------------------------------------------------------------------------------------

@dataclass
class QueryResult:
    task_id: str
    query: str
    parsed_facts: dict
    embedding_skill: str
    embedding_task: str | None
    embedding_distance: float
    own_distance: float | None
    """Distance from the query to the target task's own centroid."""
    facts_skill: str
    facts_task: str | None
    facts_distance: float
    facts_fallback: bool
    """No entry agreed with the parsed facts, so all entries were candidates."""

    @property
    def embedding_hit(self) -> bool:
        return same_task(self.embedding_task, self.task_id)

    @property
    def facts_hit(self) -> bool:
        return same_task(self.facts_task, self.task_id)


def same_task(a: str | None, b: str) -> bool:
    """Equal ids, or a canonical task and one of its point twins (same scene and instruction): a library of a point
    stream answers the canonical queries."""
    from conquer_sim.tasks import canonical_twin

    return canonical_twin(a) == canonical_twin(b)


@dataclass
class BacktestReport:
    queries_file: str
    embedder: str
    library: str
    results: list[QueryResult]
    sr: dict = field(default_factory=dict)
    """(retrieved task, target task) -> SR, filled by `sr_lookup`; None where not measured."""
    skipped_tasks: list = field(default_factory=list)
    """Tasks whose queries were left out because the (partial) library has no skill for them."""

    @property
    def total(self) -> int:
        return len(self.results)

    def hits(self, routing: str = "embedding") -> int:
        return sum(r.embedding_hit if routing == "embedding" else r.facts_hit for r in self.results)

    def misses(self, routing: str = "embedding") -> list[dict]:
        out = []
        for r in self.results:
            hit = r.embedding_hit if routing == "embedding" else r.facts_hit
            if hit:
                continue
            got = r.embedding_task if routing == "embedding" else r.facts_task
            out.append({"task_id": r.task_id, "query": r.query, "retrieved_task": got,
                        "retrieved_skill": r.embedding_skill if routing == "embedding" else r.facts_skill,
                        "distance": r.embedding_distance if routing == "embedding" else r.facts_distance,
                        "own_distance": r.own_distance, "parsed_facts": r.parsed_facts,
                        "sr_retrieved_on_target": self.sr.get((got, r.task_id)),
                        "sr_own": self.sr.get((r.task_id, r.task_id))})
        return out

    def to_dict(self) -> dict:
        return {"queries_file": self.queries_file, "embedder": self.embedder, "library": self.library,
                "skipped_tasks": self.skipped_tasks, "total": self.total, "hits": self.hits("embedding"),
                "facts_hits": self.hits("facts"),
                "misses": self.misses("embedding"), "facts_misses": self.misses("facts"),
                "results": [dict(dataclasses.asdict(r), embedding_hit=r.embedding_hit, facts_hit=r.facts_hit)
                            for r in self.results]}

    def table(self) -> str:
        """Markdown summary."""
        n = self.total
        e, f = self.hits("embedding"), self.hits("facts")
        lines = [f"| routing | self-retrieval ({Path(self.queries_file).name}, {self.embedder}) |", "|---|---|",
                 f"| embedding only | {e}/{n} = {100 * e / n:.1f}% |",
                 f"| embedding + parsed facts | {f}/{n} = {100 * f / n:.1f}% |"]
        if self.skipped_tasks:
            lines.append(f"\npartial library: the queries of {len(self.skipped_tasks)} tasks without a skill were "
                         f"left out ({', '.join(self.skipped_tasks)})")
        return "\n".join(lines)


def run_backtest(library, embedder, queries: list[tuple[str, str]] | str | os.PathLike = PROJECT_QUERIES,
                 sr_lookup: Callable[[str, str], float | None] | None = None, partial: bool = False) -> BacktestReport:
    """Route every query to the library's centroids (both routings); see the module docstring. `partial` (a
    stream's library before its last stage) leaves out the queries of tasks the library has no skill for instead of
    refusing them. A query hits an entry of its task or of the task's point twin (`same_task`), so the canonical
    queries run on a point stream's library; `sr_lookup` gets the library's own task ids."""
    from conquer_sim.tasks import canonical_twin

    from .semantics.text import parse_task_facts

    qfile = str(queries) if not isinstance(queries, list) else "<list>"
    if not isinstance(queries, list):
        queries = load_queries(queries)
    if len(library) == 0:
        raise BacktestError(f"library {library.path} is empty; build it first (build_scripted_library or training)")
    library._check_embedder(embedder)
    by_task = {}  # canonical twin of a task id -> its entry (`same_task`)
    for e in library.entries():
        by_task.setdefault(canonical_twin(e.task_id), e)
    missing = sorted({t for t, _ in queries if canonical_twin(t) not in by_task})
    if missing and partial:
        queries = [(t, q) for t, q in queries if canonical_twin(t) in by_task]
    elif missing:
        raise BacktestError(f"library {library.path} has no skill for tasks {missing} that the queries target")
    if not queries:
        raise BacktestError(f"no query targets a task that library {library.path} has a skill for "
                            f"(it has {sorted(by_task)})")
    Q = embedder.embed([q for _, q in queries])
    results = []
    for (tid, text), q in zip(queries, Q):
        top, d = library.retrieve(q)
        facts = parse_task_facts(text)
        ranked = library.rank(q, where=facts) if facts else []
        fallback = not ranked
        ftop, fd = ranked[0] if ranked else (top, d)
        own = float(np.linalg.norm(by_task[canonical_twin(tid)].centroid - q))
        results.append(QueryResult(tid, text, facts, top.id, top.task_id, d, own, ftop.id, ftop.task_id, fd, fallback))
    rep = BacktestReport(qfile, embedder.name, str(library.path), results, skipped_tasks=missing)
    if sr_lookup is not None:
        for routing in ("embedding", "facts"):
            for m in rep.misses(routing):
                target = by_task[canonical_twin(m["task_id"])].task_id  # the target under the library's own id
                for key, args in (((m["retrieved_task"], m["task_id"]), (m["retrieved_task"], target)),
                                  ((m["task_id"], m["task_id"]), (target, target))):
                    if key not in rep.sr:
                        rep.sr[key] = sr_lookup(*args)
    return rep


# ----------------------------------------------------------------------------------------------------------
# Distance calibration for the duplicate gate
# ----------------------------------------------------------------------------------------------------------

def measure_distances(embedder, task_ids=None, K: int = 16, repeats: int = 3, seed: int = 0) -> dict:
    """Centroid distances that bound the duplicate gate tau.

    ``redescription``: for each task, centroids of `repeats` independent K-description sets (new motion facts)
    and their pairwise L2 -- how far a re-trained skill on the same task lands (tau must exceed it).
    ``between_tasks``: L2 between centroids of different tasks (tau must stay below the smallest, which is a
    flat/rough pair). ``query_to_own``: the canonical instruction to its own centroid, for scale.
    """
    from conquer_sim.tasks import CANONICAL_TASK_IDS, get_task

    from .semantics.describer import FactsDescriber, TaskFacts, describe_skill

    task_ids = list(task_ids or CANONICAL_TASK_IDS)
    specs = [get_task(t) for t in task_ids]
    texts, owner = [], []
    for i, s in enumerate(specs):
        for r in range(repeats):
            texts += describe_skill(plausible_rollouts(s, K, seed + 1000 * i + 17 * r + 1), K, FactsDescriber()).texts
            owner.append((i, r))
    E = embedder.embed(texts)
    C = E.reshape(len(specs), repeats, K, -1).mean(axis=2)  # (T, R, d)
    red = [float(np.linalg.norm(C[i, a] - C[i, b])) for i in range(len(specs))
           for a in range(repeats) for b in range(a + 1, repeats)]
    c0 = C[:, 0]
    D = np.linalg.norm(c0[:, None] - c0[None], axis=2)
    pairs = [(float(D[i, j]), task_ids[i], task_ids[j]) for i in range(len(specs)) for j in range(i + 1, len(specs))]
    pairs.sort()
    per_text_spread = []
    for i in range(len(specs)):
        e = E.reshape(len(specs), repeats, K, -1)[i, 0]
        per_text_spread.append(float(np.linalg.norm(e - e.mean(0), axis=1).max()))
    instr = embedder.embed([FactsDescriber().instruction(TaskFacts.from_spec(s)) for s in specs])
    q_own = [float(np.linalg.norm(instr[i] - c0[i])) for i in range(len(specs))]

    def attr_diff(a, b):
        sa, sb = get_task(a), get_task(b)
        diff = []
        if sa.num_robots != sb.num_robots:
            diff.append("count")
        if sa.object.shape != sb.object.shape:
            diff.append("shape")
        if sa.terrain.kind != sb.terrain.kind:
            diff.append("terrain")
        return "+".join(diff)

    by_attr: dict = {}
    for d, a, b in pairs:
        by_attr.setdefault(attr_diff(a, b), []).append(d)
    return {
        "embedder": embedder.name, "K": K, "repeats": repeats,
        "redescription": {"max": max(red), "mean": float(np.mean(red)), "min": min(red)},
        "description_to_centroid_max": max(per_text_spread),
        "between_tasks": {"min": pairs[0][0], "min_pair": pairs[0][1:],
                          "median": float(np.median([p[0] for p in pairs])), "max": pairs[-1][0]},
        "between_tasks_by_difference": {k: {"min": min(v), "max": max(v), "mean": float(np.mean(v))}
                                        for k, v in sorted(by_attr.items())},
        "instruction_to_own_centroid": {"min": min(q_own), "max": max(q_own)},
        "closest_pairs": pairs[:5],
    }
