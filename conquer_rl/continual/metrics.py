"""Continual-learning metrics of the task-performance matrix, as the paper's metrics appendix defines them.

Units: every success rate (SR) and metric here is a FRACTION in [0, 1] (FWT and BWT in [-1, 1]); the paper
reports them as percentages, so multiply by 100 for its tables (`report` does).

Index convention (the paper, 1-based): "R_{i,j} denotes the success rate on task j after the method has completed
training on task i". Here 0-based: ``R[i, j]`` = SR on task j (column) measured after training stage i (row) of
the stream, so row i is Algorithm 2's evaluation of all T tasks after stage i, the diagonal is "just trained",
entries j < i are old tasks and entries j > i are future (not yet trained, zero-shot) tasks. ``b[j]`` is the
zero-shot SR of the frozen backbone on task j.

    final_sr = 1/T         sum_j          R[T-1, j]             (mean of the last row)
    fwt      = 2/(T(T-1))  sum_{i<j}      (R[i, j] - b[j])      (strict upper triangle: task j not yet trained)
    bwt      = 1/(T-1)     sum_{i<T-1}    (R[T-1, i] - R[i, i]) (no backbone subtraction)
    G_i      = 1/T         sum_j          R[i, j]               (growth curve: ALL-task mean after stage i)

`StreamResult` is the schema of a stream run's ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

METRIC_KEYS = ("final_sr", "fwt", "bwt")
CONTINUAL = "continual"
"""Protocol of methods with a full T x T matrix: Final SR, FWT, BWT and the growth curve."""
FINAL_ONLY = "final"
"""Protocol of non-continual references (the paper's Multitask, PSEC, HiSSD): Final SR only, no FWT/BWT."""


# ------------------------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------------------------

def _check_sr(a: np.ndarray, name: str) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(k) for k in np.argwhere(bad)[0])
        raise ValueError(f"{name}{list(idx)} = {a[idx]!r} is not a finite number (SR must be in [0, 1])")
    bad = (a < 0.0) | (a > 1.0)
    if bad.any():
        idx = tuple(int(k) for k in np.argwhere(bad)[0])
        hint = " (SR is a fraction, not a percentage: divide by 100)" if 1.0 < a[idx] <= 100.0 else ""
        raise ValueError(f"{name}{list(idx)} = {float(a[idx])!r} is outside [0, 1]{hint}")


def as_matrix(R: Any, *, square: bool = True) -> np.ndarray:
    """R as a float64 (S, T) array of SRs in [0, 1]; ``square`` requires S == T (a finished stream)."""
    try:
        a = np.asarray(R, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"R must be a 2-D array of success rates (rows of equal length): {e}") from None
    if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"R must be a non-empty 2-D matrix (stages x tasks); got shape {a.shape}")
    if square and a.shape[0] != a.shape[1]:
        raise ValueError(f"R must be square (T x T: one row per finished stage, one column per task); got shape "
                         f"{a.shape}")
    if a.shape[0] > a.shape[1]:
        raise ValueError(f"R has more stages ({a.shape[0]}) than tasks ({a.shape[1]}); shape {a.shape}")
    _check_sr(a, "R")
    return a


def as_baseline(b: Any, num_tasks: int) -> np.ndarray:
    """b as a float64 (T,) array of backbone zero-shot SRs in [0, 1], checked against R's task count."""
    try:
        v = np.asarray(b, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"b must be a 1-D array of backbone zero-shot success rates: {e}") from None
    if v.ndim != 1:
        raise ValueError(f"b must be 1-D (one backbone zero-shot SR per task); got shape {v.shape}")
    if v.shape[0] != num_tasks:
        raise ValueError(f"b has {v.shape[0]} entries but R has {num_tasks} tasks (columns); they must match")
    _check_sr(v, "b")
    return v


def _need_two(T: int, what: str) -> None:
    if T < 2:
        raise ValueError(f"{what} needs a stream of at least 2 tasks; got T = {T}")


# ------------------------------------------------------------------------------------------------------------
# metrics
# ------------------------------------------------------------------------------------------------------------

def final_sr(R: Any) -> float:
    """Final SR (fraction): mean over the T tasks of the last row, 1/T sum_j R[T-1, j]. R must be T x T."""
    a = as_matrix(R)
    return float(a[-1].mean())


def fwt(R: Any, b: Any) -> float:
    """Forward transfer (fraction): 2/(T(T-1)) sum_{i<j} (R[i, j] - b[j]) over the strict upper triangle."""
    a = as_matrix(R)
    T = a.shape[0]
    _need_two(T, "FWT")
    v = as_baseline(b, T)
    iu, ju = np.triu_indices(T, k=1)
    return float(2.0 / (T * (T - 1)) * np.sum(a[iu, ju] - v[ju]))


def bwt(R: Any) -> float:
    """Backward transfer (fraction): 1/(T-1) sum_{i<T-1} (R[T-1, i] - R[i, i]); negative = forgetting."""
    a = as_matrix(R)
    T = a.shape[0]
    _need_two(T, "BWT")
    i = np.arange(T - 1)
    return float(np.sum(a[-1, i] - a[i, i]) / (T - 1))


def growth_curve(R: Any, *, seen_only: bool = False) -> list[float]:
    """Growth curve (fractions), one value per finished stage: G_i = 1/T sum_j R[i, j] (the paper's, all tasks).

    R may be (S, T) with S <= T (a stream still running). ``seen_only=True`` gives the alternative
    1/(i+1) sum_{j<=i} R[i, j] (tasks trained so far), which the paper does NOT use.
    """
    a = as_matrix(R, square=False)
    if seen_only:
        return [float(a[i, : i + 1].mean()) for i in range(a.shape[0])]
    return [float(x) for x in a.mean(axis=1)]


def prefix_metrics(R: Any, b: Any) -> dict:
    """{tasks: k, final_sr, fwt, bwt} of an unfinished stream's k finished stages (R is k x T, k >= 2): the metrics of
    the k-task stream it began with, since R[i, j] for i, j < k does not depend on the tasks after them."""
    a = as_matrix(R, square=False)
    k = a.shape[0]
    m = compute_metrics(a[:, :k], as_baseline(b, a.shape[1])[:k])
    return {"tasks": k, "final_sr": m["final_sr"], "fwt": m["fwt"], "bwt": m["bwt"]}


def compute_metrics(R: Any, b: Any | None = None, *, protocol: str = CONTINUAL) -> dict:
    """All metrics of one run as plain floats: {final_sr, fwt, bwt, growth} (fractions).

    ``protocol="continual"``: R is T x T and b (T,) is required; ``protocol="final"`` (non-continual references):
    R is 1 x T (or T x T, last row used), fwt/bwt are None and growth is [final_sr].
    """
    if protocol == CONTINUAL:
        a = as_matrix(R)
        if b is None:
            raise ValueError("FWT needs b, the backbone's zero-shot SR per task (protocol 'continual')")
        return {"final_sr": final_sr(a), "fwt": fwt(a, b), "bwt": bwt(a), "growth": growth_curve(a)}
    if protocol == FINAL_ONLY:
        a = as_matrix(R, square=False)
        if a.shape[0] not in (1, a.shape[1]):
            raise ValueError(f"protocol 'final' takes R of shape (1, T) or (T, T); got {a.shape}")
        if b is not None:
            as_baseline(b, a.shape[1])
        f = float(a[-1].mean())
        return {"final_sr": f, "fwt": None, "bwt": None, "growth": [f]}
    raise ValueError(f"protocol must be {CONTINUAL!r} or {FINAL_ONLY!r}; got {protocol!r}")


# ------------------------------------------------------------------------------------------------------------
# seeds
# ------------------------------------------------------------------------------------------------------------

def mean_std(values: Iterable[float | None]) -> dict:
    """{mean, std, n} over seeds: the mean and SAMPLE std (ddof=1) of the non-None values (std None if n < 2)."""
    xs = [float(x) for x in values if x is not None]
    for x in xs:
        if not math.isfinite(x):
            raise ValueError(f"cannot aggregate a non-finite value {x!r}")
    if not xs:
        return {"mean": None, "std": None, "n": 0}
    arr = np.asarray(xs, dtype=np.float64)
    return {"mean": float(arr.mean()), "std": float(arr.std(ddof=1)) if arr.size > 1 else None, "n": int(arr.size)}


def aggregate_seeds(runs: Sequence[Mapping[str, Any]]) -> dict:
    """Mean +- sample std over seeds of final_sr, fwt, bwt, per-task final SR and the growth curve.

    ``runs``: metric dicts (e.g. `compute_metrics` outputs or summary.json dicts) of ONE method on one stream.
    Returns {"final_sr": {mean, std, n}, "fwt": ..., "bwt": ..., "growth": {mean: [..], std: [..], n},
    "per_task": {mean: [..], std: [..], n}} (per_task only when every run has R).
    """
    if not runs:
        raise ValueError("aggregate_seeds needs at least one run")
    out: dict = {k: mean_std(r.get(k) for r in runs) for k in METRIC_KEYS}
    out["growth"] = _stack_mean_std([r.get("growth") for r in runs], "growth")
    if all(r.get("R") is not None for r in runs):
        out["per_task"] = _stack_mean_std([as_matrix(r["R"], square=False)[-1] for r in runs], "last row of R")
    return out


def _stack_mean_std(rows: list, what: str) -> dict:
    rows = [r for r in rows if r is not None]
    if not rows:
        return {"mean": None, "std": None, "n": 0}
    lens = {len(r) for r in rows}
    if len(lens) != 1:
        raise ValueError(f"cannot aggregate {what} of different lengths {sorted(lens)} across seeds")
    a = np.asarray(rows, dtype=np.float64)
    std = [float(x) for x in a.std(axis=0, ddof=1)] if a.shape[0] > 1 else None
    return {"mean": [float(x) for x in a.mean(axis=0)], "std": std, "n": int(a.shape[0])}


# ------------------------------------------------------------------------------------------------------------
# summary.json schema
# ------------------------------------------------------------------------------------------------------------

@dataclass
class StreamResult:
    """One run of one method on one stream: the keys of its ``summary.json`` (SRs as fractions).

    Required keys: stream, method, seed, task_ids, R. ``R`` is (S, T): S = T when the stream finished, fewer rows
    while it runs, one row for a 'final'-protocol method. Optional: budget (iterations per task), card (GPU/CPU
    name), b (backbone zero-shot SR per task, required for FWT), protocol ('continual' | 'final'), final_sr / fwt /
    bwt / growth (recomputed from R and b by `with_metrics`), library (path of the skill library, relative to
    the run directory or absolute), descriptors {skill_id: [floats]} and queries {task_id: [floats]} (for the
    report's 2-D map). Unknown keys are kept in ``extra`` and written back unchanged.
    """

    stream: str
    method: str
    seed: int
    task_ids: list[str]
    R: list[list[float]]
    b: list[float] | None = None
    budget: int | None = None
    card: str | None = None
    protocol: str = CONTINUAL
    final_sr: float | None = None
    fwt: float | None = None
    bwt: float | None = None
    growth: list[float] | None = None
    library: str | None = None
    descriptors: dict[str, list[float]] | None = None
    queries: dict[str, list[float]] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    REQUIRED = ("stream", "method", "seed", "task_ids", "R")

    def __post_init__(self) -> None:
        a = as_matrix(self.R, square=False)
        if a.shape[1] != len(self.task_ids):
            raise ValueError(f"R has {a.shape[1]} columns but task_ids has {len(self.task_ids)} tasks")
        if self.b is not None:
            as_baseline(self.b, a.shape[1])
        if self.protocol not in (CONTINUAL, FINAL_ONLY):
            raise ValueError(f"protocol must be {CONTINUAL!r} or {FINAL_ONLY!r}; got {self.protocol!r}")

    @property
    def finished(self) -> bool:
        """True when R has every stage (T x T), or one row for a 'final'-protocol method."""
        S, T = np.shape(self.R)
        return S == T or (self.protocol == FINAL_ONLY and S == 1)

    def with_metrics(self) -> "StreamResult":
        """A copy whose final_sr / fwt / bwt / growth are computed from R and b (partial stream: growth only)."""
        if not self.finished:
            m = {"final_sr": None, "fwt": None, "bwt": None, "growth": growth_curve(self.R)}
        elif self.protocol == FINAL_ONLY:
            m = compute_metrics(self.R, self.b, protocol=FINAL_ONLY)
        else:  # continual; FWT needs b and, like BWT, T >= 2
            a = as_matrix(self.R)
            T = a.shape[0]
            m = {"final_sr": final_sr(a), "fwt": fwt(a, self.b) if self.b is not None and T > 1 else None,
                 "bwt": bwt(a) if T > 1 else None, "growth": growth_curve(a)}
        return dataclasses.replace(self, **m)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "StreamResult":
        """Parse a summary.json dict; ``task ids`` / ``tasks`` are accepted for task_ids."""
        d = dict(d)
        if "task_ids" not in d:
            for alias in ("task ids", "tasks"):
                if alias in d:
                    d["task_ids"] = d.pop(alias)
                    break
        missing = [k for k in cls.REQUIRED if k not in d]
        if missing:
            raise ValueError(f"summary is missing required key(s) {missing} (has {sorted(d)})")
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        extra = {k: v for k, v in d.items() if k not in names}
        extra.update(d.get("extra") or {})
        kw = {k: v for k, v in d.items() if k in names}
        kw["task_ids"] = [str(t) for t in kw["task_ids"]]
        return cls(**kw, extra=extra)

    @classmethod
    def load(cls, path: str | Path) -> "StreamResult":
        """Read ``path`` (a summary.json, or a run directory holding one)."""
        p = Path(path)
        if p.is_dir():
            p = p / "summary.json"
        if not p.is_file():
            raise FileNotFoundError(f"no summary.json at {p}")
        try:
            d = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{p} is not valid JSON: {e}") from None
        try:
            return cls.from_dict(d)
        except ValueError as e:
            raise ValueError(f"{p}: {e}") from None

    def to_dict(self) -> dict:
        """The summary.json dict (extra keys merged at top level)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "extra"}
        d.update(self.extra)
        return d
