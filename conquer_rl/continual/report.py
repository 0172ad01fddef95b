"""`write_report`: tables and figures of one or more stream runs (their ``summary.json``), for a paper.

Reads each run's summary.json (schema: `metrics.StreamResult`), recomputes Final SR / FWT / BWT / growth from R and
b, groups runs by method (several seeds -> mean +- sample std, ddof=1) and writes into ``out_dir``:

    main_results.md / .csv        Final SR, FWT, BWT per method (percent)
    paired.md / .csv              Conquer's Final SR minus each other method's on their shared seeds: per-seed
                                  margins, mean +- sample std and a paired t-test (only with >= 2 shared seeds)
    per_task_final_sr.md / .csv   rows = tasks, columns = methods (+ Backbone b), last row = mean (percent)
    growth_curves.png             G_i (all-task mean SR after stage i) per method, +-1 std band
    final_sr_bar.png              Final SR per method with 1-std error bars
    skill_map.png                 2-D PCA map of skill descriptors and task queries (only when a run provides them)
    report.md                     all of the above in one page
    report.json                   the returned dict

Figures use matplotlib's Agg backend (no display needed); matplotlib is imported only when figures are drawn.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .metrics import FINAL_ONLY, StreamResult, aggregate_seeds, mean_std, prefix_metrics

METHOD_ORDER = ("conquer", "multitask", "ewc", "finetune", "scratch", "multihead", "random")
"""Column / row order of methods in the tables (others follow in the order first seen)."""
DISPLAY = {"conquer": "Conquer", "multitask": "Multitask", "ewc": "EWC", "finetune": "Fine-tune",
           "scratch": "Scratch", "multihead": "Multihead", "random": "Random", "psec": "PSEC", "hissd": "HiSSD"}
DASH = "—"
PAPER_TABLES = Path(__file__).with_name("paper_tables.json")


def load_paper_tables() -> dict:
    """The paper's per-task final-SR table, main results (as stated in its text) and ablation table (percent)."""
    return json.loads(PAPER_TABLES.read_text())


# ------------------------------------------------------------------------------------------------------------
# loading and grouping
# ------------------------------------------------------------------------------------------------------------

def find_summaries(d: Path) -> list[Path]:
    """``d/summary.json`` if present, else every stream summary.json below ``d`` (ones with 'R' and 'method')."""
    d = Path(d)
    if (d / "summary.json").is_file():
        return [d / "summary.json"]
    if not d.is_dir():
        raise FileNotFoundError(f"{d} is neither a run directory (with summary.json) nor a directory of runs")
    out = []
    for p in sorted(d.rglob("summary.json")):
        try:
            s = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(s, dict) and "R" in s and "method" in s:
            out.append(p)
    if not out:
        raise FileNotFoundError(f"no stream summary.json (with keys 'method' and 'R') under {d}")
    return out


def _order(methods: list[str]) -> list[str]:
    known = [m for m in METHOD_ORDER if m in methods]
    return known + [m for m in methods if m not in known]


def _group(runs: list[tuple[Path, StreamResult]]) -> dict[str, list[tuple[Path, StreamResult]]]:
    by_method: dict[str, list] = {}
    for p, r in runs:
        by_method.setdefault(r.method, []).append((p, r))
    groups: dict[str, list] = {}
    for m in _order(list(by_method)):
        budgets = list(dict.fromkeys(r.budget for _, r in by_method[m]))
        for bud in budgets:  # one group per (method, budget); label with the budget only when it varies
            label = m if len(budgets) == 1 else f"{m}@{bud}"
            groups[label] = sorted(((p, r) for p, r in by_method[m] if r.budget == bud),
                                   key=lambda run: run[1].seed)  # seed order, not path order (s10 before s2)
    return groups


# ------------------------------------------------------------------------------------------------------------
# formatting
# ------------------------------------------------------------------------------------------------------------

def _pct(x: float | None, digits: int = 1) -> str:
    return DASH if x is None else f"{100.0 * x:.{digits}f}"


def _pm(ms: dict, digits: int = 1) -> str:
    if ms.get("mean") is None:
        return DASH
    s = _pct(ms["mean"], digits)
    return s if ms.get("std") is None else f"{s} ± {_pct(ms['std'], digits)}"


def _csv_num(x: float | None) -> str:
    return "" if x is None else f"{100.0 * x:.4f}"


def _md_table(header: list[str], rows: list[list[str]], align: list[str] | None = None) -> str:
    align = align or ["l"] + ["r"] * (len(header) - 1)
    sep = ["---:" if a == "r" else ":---" for a in align]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(sep) + " |"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _name(label: str) -> str:
    base, _, bud = label.partition("@")
    return DISPLAY.get(base, base) + (f" (budget {bud})" if bud else "")


# ------------------------------------------------------------------------------------------------------------
# figures
# ------------------------------------------------------------------------------------------------------------

def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _plot_growth(path: Path, groups: dict, aggs: dict, task_ids: list[str]) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=150)
    T = len(task_ids)
    for k, label in enumerate(groups):
        color = f"C{k % 10}"
        g = aggs[label]["growth"]
        if g["mean"] is None:
            continue
        mean = 100.0 * np.asarray(g["mean"])
        if groups[label][0][1].protocol == FINAL_ONLY:  # a reference without stages: a horizontal line
            ax.axhline(mean[-1], ls="--", lw=1.2, label=f"{_name(label)} (final SR)", color=color)
            continue
        x = np.arange(1, len(mean) + 1)
        ax.plot(x, mean, marker="o", ms=3, lw=1.5, color=color, label=f"{_name(label)} (n={g['n']})")
        if g["std"] is not None:
            std = 100.0 * np.asarray(g["std"])
            ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, lw=0)
    ax.set_xlabel("stage i (tasks trained)")
    ax.set_ylabel("G_i: mean SR over all tasks (%)")
    ax.set_xlim(0.5, T + 0.5)
    ax.set_ylim(0, 105)
    ax.set_xticks(range(1, T + 1))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("Growth curve")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_bars(path: Path, groups: dict, aggs: dict) -> None:
    plt = _plt()
    labels = [lb for lb in groups if aggs[lb]["final_sr"]["mean"] is not None]
    means = [100.0 * aggs[lb]["final_sr"]["mean"] for lb in labels]
    stds = [100.0 * aggs[lb]["final_sr"]["std"] if aggs[lb]["final_sr"]["std"] is not None else 0.0 for lb in labels]
    colors = [f"C{list(groups).index(lb) % 10}" for lb in labels]  # same colour as in the growth curves
    fig, ax = plt.subplots(figsize=(max(4.0, 1.0 + 0.9 * len(labels)), 4.0), dpi=150)
    x = np.arange(len(labels))
    ax.bar(x, means, color=colors, alpha=0.85)
    ax.errorbar(x, means, yerr=[s if s > 0 else np.nan for s in stds], fmt="none", ecolor="k", capsize=4)
    for xi, m, s in zip(x, means, stds):
        ax.text(xi, min(m + s + 1.5, 103), f"{m:.1f}", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x)
    ax.set_xticklabels([_name(lb) for lb in labels], rotation=20, ha="right")
    ax.set_ylabel("Final SR (%)")
    ax.set_ylim(0, 108)
    ax.set_title("Final SR (error bars: 1 sample std over seeds)", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _vectors(p: Path, r: StreamResult) -> tuple[dict, dict, str]:
    """(descriptors, queries, where from) of one run; descriptors from summary or its `library` directory."""
    entry_task = {a["entry"]: a["task"] for a in r.extra.get("library_actions", []) if a.get("entry")}
    desc = {f"{k} ({entry_task[k]})" if k in entry_task else str(k): v for k, v in (r.descriptors or {}).items()}
    src = "summary.json"
    if not desc and r.library:
        lib = Path(r.library)
        if not lib.is_absolute():
            lib = p.parent / lib
        if (lib / "index.json").is_file():
            from ..library import SkillLibrary

            L = SkillLibrary.open(lib)
            desc = {f"{e.id} ({e.task_id})" if e.task_id else e.id: e.centroid.tolist() for e in L.entries()}
            src = f"library {lib}"
    return desc, {str(k): v for k, v in (r.queries or {}).items()}, src


def pca_2d(X: np.ndarray) -> np.ndarray:
    """Rows of X projected on their first two principal components (centred; numpy SVD). (N, d) -> (N, 2)."""
    X = np.asarray(X, dtype=np.float64)
    Xc = X - X.mean(axis=0, keepdims=True)
    _, _, Vt = np.linalg.svd(Xc, full_matrices=False)
    Y = Xc @ Vt[:2].T
    if Y.shape[1] < 2:
        Y = np.pad(Y, ((0, 0), (0, 2 - Y.shape[1])))
    return Y


def _plot_map(path: Path, desc: dict, queries: dict, title: str) -> None:
    plt = _plt()
    names_d, names_q = list(desc), list(queries)
    X = np.asarray([desc[k] for k in names_d] + [queries[k] for k in names_q], dtype=np.float64)
    Y = pca_2d(X)
    Yd, Yq = Y[: len(names_d)], Y[len(names_d):]
    fig, ax = plt.subplots(figsize=(6.5, 5.5), dpi=150)
    if len(names_d):
        ax.scatter(Yd[:, 0], Yd[:, 1], marker="o", s=40, c="C0", label="skill descriptor c_i")
    if len(names_q):
        ax.scatter(Yq[:, 0], Yq[:, 1], marker="x", s=40, c="C3", label="task query q_j")
    for (x, y), n in zip(Yd, names_d):
        ax.annotate(n, (x, y), fontsize=6, color="C0", xytext=(3, 3), textcoords="offset points")
    for (x, y), n in zip(Yq, names_q):
        ax.annotate(n, (x, y), fontsize=6, color="C3", xytext=(3, -8), textcoords="offset points")
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------------------
# the report
# ------------------------------------------------------------------------------------------------------------

REFERENCE = "conquer"
"""The method every other one is compared with, seed by seed, in paired.md."""


def paired_margins(groups: dict[str, list[tuple[Path, StreamResult]]]) -> dict[str, dict]:
    """Per method (label) other than Conquer: Conquer's Final SR minus the method's on each seed both finished
    (the Conquer group of the same budget when there are several), their mean +- sample std and a paired t-test
    (scipy's `ttest_rel`; t and p are None when the margins are all equal). Methods sharing fewer than 2 seeds with
    Conquer are left out."""
    from scipy.stats import ttest_rel

    refs = [lb for lb in groups if lb == REFERENCE or lb.startswith(REFERENCE + "@")]
    out: dict[str, dict] = {}
    if not refs:
        return out
    for label, members in groups.items():
        if label in refs:
            continue
        budget = members[0][1].budget
        ref = next((lb for lb in refs if groups[lb][0][1].budget == budget), refs[0])
        mine = {r.seed: r.final_sr for _, r in members if r.finished}
        theirs = {r.seed: r.final_sr for _, r in groups[ref] if r.finished}
        seeds = sorted(set(mine) & set(theirs))
        if len(seeds) < 2:
            continue
        a, b = np.array([theirs[s] for s in seeds]), np.array([mine[s] for s in seeds])
        d = a - b
        t, p = (None, None) if np.ptp(d) == 0 else map(float, ttest_rel(a, b))
        out[label] = {"reference": ref, "seeds": seeds, "margins": [float(x) for x in d], **mean_std(d), "t": t, "p": p}
    return out


def _prefix_sentence(r: StreamResult) -> str | None:
    """'over its first k tasks (...): Final SR, FWT, BWT' of an unfinished continual run with k >= 2 finished stages
    (`prefix_metrics`), else None."""
    if len(r.R) < 2 or r.b is None or r.protocol == FINAL_ONLY:
        return None
    pre = prefix_metrics(r.R, r.b)
    return (f"over its first {pre['tasks']} tasks (the {pre['tasks']}-task stream it began with): Final SR "
            f"{_pct(pre['final_sr'])}%, FWT {100 * pre['fwt']:+.1f}%, BWT {100 * pre['bwt']:+.1f}%")


def progress_tables(p: Path, r: StreamResult) -> tuple[str, list[list[str]]]:
    """An unfinished continual run's task-performance matrix so far as Markdown (percent; the b row, then one row per
    finished stage, its own task's entry in bold; the prefix metrics under it) and CSV rows (run, row, then R or b
    per task, percent)."""
    tasks = r.task_ids
    md_rows = [["b (zero-shot)"] + [_pct(x) for x in r.b]]
    csv_rows = [[str(p), "b"] + [_csv_num(x) for x in r.b]]
    for i, row in enumerate(r.R):
        md_rows.append([f"{i:02d} `{tasks[i]}`"] + [f"**{_pct(x)}**" if j == i else _pct(x) for j, x in enumerate(row)])
        csv_rows.append([str(p), f"{i:02d}-{tasks[i]}"] + [_csv_num(x) for x in row])
    md = (f"`{p}` ({_name(r.method)}, seed {r.seed}, budget {r.budget}): {len(r.R)} of {len(tasks)} stages "
          "finished. Rows of R so far, percent (row i: every task after stage i; bold: the task stage i trained).\n\n"
          + _md_table(["Row"] + [f"`{t}`" for t in tasks], md_rows))
    prefix = _prefix_sentence(r)
    if prefix:
        md += f"\n{prefix[0].upper()}{prefix[1:]}.\n"
    return md, csv_rows


def write_report(run_dirs: Sequence[str | Path], out_dir: str | Path) -> dict:
    """Write the tables (Markdown + CSV) and figures (PNG) of the runs in ``run_dirs`` into ``out_dir``.

    Each entry of ``run_dirs`` is a run directory (with summary.json) or a directory holding several. All runs
    must be on one stream (same task ids, same order). Returns {stream, task_ids, methods: {label: {runs, seeds,
    budget, cards, protocol, final_sr, fwt, bwt, growth, per_task}}, files: {name: path}, notes: [...]}, the
    aggregated metrics as fractions ({mean, std, n}).
    """
    if not run_dirs:
        raise ValueError("write_report needs at least one run directory")
    out = Path(out_dir)
    notes: list[str] = []
    runs: list[tuple[Path, StreamResult]] = []
    for d in run_dirs:
        for p in find_summaries(Path(d)):
            if not json.loads(p.read_text()).get("R"):  # a run begun on the device, no stage finished yet
                notes.append(f"{p}: no finished stage yet; left out")
                continue
            r = StreamResult.load(p)
            rr = r.with_metrics()
            for k in ("final_sr", "fwt", "bwt"):
                a, b = getattr(r, k), getattr(rr, k)
                if a is not None and b is not None and abs(a - b) > 1e-6:
                    notes.append(f"{p}: stored {k}={a:.6f} differs from {b:.6f} recomputed from R and b; "
                                 "the report uses the recomputed value")
            if not rr.finished:
                note = (f"{p}: stream unfinished ({len(rr.R)} of {len(rr.task_ids)} stages); of it only its growth "
                        "curve and its rows of R so far (progress.md) are reported")
                prefix = _prefix_sentence(rr)
                notes.append(note + (f"; {prefix}" if prefix else ""))
            runs.append((p, rr))
    if not runs:
        raise ValueError(f"no run in {[str(d) for d in run_dirs]} has a finished stage: nothing to report")
    task_ids = runs[0][1].task_ids
    for p, r in runs[1:]:
        if r.task_ids != task_ids:
            raise ValueError(f"{p} is on a different task list {r.task_ids} (stream {r.stream!r}) than "
                             f"{runs[0][0]} {task_ids} (stream {runs[0][1].stream!r}); report one stream at a time")
    stream = runs[0][1].stream
    groups = _group(runs)

    aggs: dict[str, dict] = {}
    for label, members in groups.items():
        rs = [r for _, r in members]
        seeds = [r.seed for r in rs]
        if len(set(seeds)) != len(seeds):
            notes.append(f"{label}: seed(s) repeated across runs {seeds}; each run still counts once")
        fin = [r for r in rs if r.finished]
        empty = {"mean": None, "std": None, "n": 0}
        agg = aggregate_seeds([r.to_dict() for r in fin]) if fin else {k: empty for k in ("final_sr", "fwt", "bwt")}
        longest = max(len(r.growth or []) for r in rs)  # unfinished runs of other lengths stay out of the curve
        curves = [{"growth": r.growth} for r in rs if r.growth and len(r.growth) == longest]
        grow = aggregate_seeds(curves)["growth"] if curves else empty
        aggs[label] = {
            "method": rs[0].method, "runs": [str(p) for p, _ in members], "seeds": seeds,
            "budget": rs[0].budget, "cards": sorted({str(r.card) for r in rs if r.card}),
            "protocol": rs[0].protocol,
            "final_sr": agg["final_sr"], "fwt": agg["fwt"], "bwt": agg["bwt"], "growth": grow,
            "per_task": agg.get("per_task", {"mean": None, "std": None, "n": 0}),
        }
    bs = [r.b for _, r in runs if r.b is not None]
    backbone = [float(x) for x in np.mean(np.asarray(bs, dtype=np.float64), axis=0)] if bs else None
    if bs and any(not np.allclose(x, bs[0]) for x in bs):
        notes.append("runs disagree on the backbone zero-shot SR b; the Backbone column is their mean")

    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}

    # main results ---------------------------------------------------------------------------------------
    hdr = ["Method", "Seeds", "Budget", "Final SR (%)", "FWT (%)", "BWT (%)"]
    md_rows, csv_rows = [], []
    for label, a in aggs.items():
        md_rows.append([_name(label), str(a["final_sr"]["n"] or len(a["seeds"])), DASH if a["budget"] is None
                        else str(a["budget"]), _pm(a["final_sr"]), _pm(a["fwt"]), _pm(a["bwt"])])
        csv_rows.append([label, a["final_sr"]["n"], "" if a["budget"] is None else a["budget"],
                         " ".join(map(str, a["seeds"])), " ".join(a["cards"]),
                         *(_csv_num(a[k][s]) for k in ("final_sr", "fwt", "bwt") for s in ("mean", "std"))])
    main_md = (f"Main results on stream `{stream}` ({len(task_ids)} tasks): mean ± sample std over seeds, percent. "
               f"{DASH} = not defined for the method's protocol or not available.\n\n" + _md_table(hdr, md_rows))
    (out / "main_results.md").write_text(main_md)
    _write_csv(out / "main_results.csv", ["method", "n", "budget", "seeds", "cards", "final_sr_mean",
                                          "final_sr_std", "fwt_mean", "fwt_std", "bwt_mean", "bwt_std"], csv_rows)
    files["main_results.md"] = str(out / "main_results.md")
    files["main_results.csv"] = str(out / "main_results.csv")

    # paired comparison with Conquer -----------------------------------------------------------------------
    paired = paired_margins(groups)
    if paired:
        hdr = ["Method", "Shared seeds", "Margins (pp)", "Mean ± std (pp)", "t", "p (two-sided)"]
        md_rows = [[_name(lb), " ".join(map(str, a["seeds"])), " ".join(f"{100 * m:+.1f}" for m in a["margins"]),
                    _pm(a), DASH if a["t"] is None else f"{a['t']:.2f}", DASH if a["p"] is None else f"{a['p']:.3f}"]
                   for lb, a in paired.items()]
        paired_md = (f"{_name(REFERENCE)}'s Final SR minus each method's, paired over the seeds both ran "
                     "(percentage points; t-test on the per-seed margins, n - 1 degrees of freedom).\n\n"
                     + _md_table(hdr, md_rows))
        (out / "paired.md").write_text(paired_md)
        _write_csv(out / "paired.csv", ["method", "seeds", "margins", "mean", "std", "t", "p"],
                   [[lb, " ".join(map(str, a["seeds"])), " ".join(_csv_num(m) for m in a["margins"]),
                     _csv_num(a["mean"]), _csv_num(a["std"]), "" if a["t"] is None else f"{a['t']:.4f}",
                     "" if a["p"] is None else f"{a['p']:.4f}"] for lb, a in paired.items()])
        files["paired.md"], files["paired.csv"] = str(out / "paired.md"), str(out / "paired.csv")

    # per-task final SR ----------------------------------------------------------------------------------
    cols = list(aggs)
    hdr = ["Task"] + [f"{_name(c)} (%)" for c in cols] + (["Backbone (%)"] if backbone else [])
    md_rows, csv_rows = [], []
    for j, t in enumerate(task_ids):
        cells, cc = [f"`{t}`"], [t]
        for c in cols:
            pt = aggs[c]["per_task"]
            m = None if pt["mean"] is None else pt["mean"][j]
            s = None if pt["std"] is None else pt["std"][j]
            cells.append(_pct(m))
            cc += [_csv_num(m), _csv_num(s)]
        if backbone:
            cells.append(_pct(backbone[j]))
            cc.append(_csv_num(backbone[j]))
        md_rows.append(cells)
        csv_rows.append(cc)
    mean_cells, mean_cc = ["**Mean**"], ["mean"]
    for c in cols:
        pt = aggs[c]["per_task"]
        m = None if pt["mean"] is None else float(np.mean(pt["mean"]))
        mean_cells.append(DASH if m is None else f"**{_pct(m)}**")
        mean_cc += [_csv_num(m), ""]
    if backbone:
        mean_cells.append(f"**{_pct(float(np.mean(backbone)))}**")
        mean_cc.append(_csv_num(float(np.mean(backbone))))
    md_rows.append(mean_cells)
    csv_rows.append(mean_cc)
    per_md = ("Per-task final SR (last row of R; mean over seeds, percent; per-seed std in the CSV). Backbone = "
              "zero-shot SR b of the frozen backbone.\n\n" + _md_table(hdr, md_rows))
    (out / "per_task_final_sr.md").write_text(per_md)
    _write_csv(out / "per_task_final_sr.csv",
               ["task"] + [f"{c}_{s}" for c in cols for s in ("mean", "std")] + (["backbone"] if backbone else []),
               csv_rows)
    files["per_task_final_sr.md"] = str(out / "per_task_final_sr.md")
    files["per_task_final_sr.csv"] = str(out / "per_task_final_sr.csv")

    # unfinished runs: R so far --------------------------------------------------------------------------
    partial = [(p, r) for p, r in runs if not r.finished and r.R and r.b is not None and r.protocol != FINAL_ONLY]
    progress_md = None
    if partial:
        tables = [progress_tables(p, r) for p, r in partial]
        progress_md = "## Unfinished runs\n\n" + "\n".join(md for md, _ in tables)
        (out / "progress.md").write_text(progress_md)
        _write_csv(out / "progress.csv", ["run", "row"] + task_ids, [row for _, rows in tables for row in rows])
        files["progress.md"], files["progress.csv"] = str(out / "progress.md"), str(out / "progress.csv")

    # figures --------------------------------------------------------------------------------------------
    _plot_growth(out / "growth_curves.png", groups, aggs, task_ids)
    files["growth_curves.png"] = str(out / "growth_curves.png")
    _plot_bars(out / "final_sr_bar.png", groups, aggs)
    files["final_sr_bar.png"] = str(out / "final_sr_bar.png")

    map_note = None
    for label, members in groups.items():  # the first run (in method order) that has vectors
        for p, r in members:
            desc, qs, src = _vectors(p, r)
            if not desc and not qs:
                continue
            dims = {len(v) for v in list(desc.values()) + list(qs.values())}
            if len(dims) != 1:
                map_note = f"{p}: descriptors/queries of different dimensions {sorted(dims)}; no map drawn"
                break
            if len(desc) + len(qs) < 2:
                map_note = f"{p}: fewer than 2 vectors; no map drawn"
                break
            _plot_map(out / "skill_map.png", desc, qs,
                      f"{_name(label)} seed {r.seed}: {len(desc)} skill descriptors ({src}), {len(qs)} queries; PCA")
            files["skill_map.png"] = str(out / "skill_map.png")
            map_note = f"skill map from {p} ({len(desc)} descriptors from {src}, {len(qs)} queries)"
            break
        if map_note:
            break
    if map_note is None:
        map_note = ("no skill map: no run provides `descriptors`/`queries` in summary.json or a `library` "
                    "directory with an index.json")
    notes.append(map_note)

    # one page + json ------------------------------------------------------------------------------------
    page = [f"# Report: stream `{stream}`\n", main_md, *([paired_md] if paired else []),
            "![Final SR](final_sr_bar.png)\n", per_md, *([progress_md] if progress_md else []),
            "![Growth curves](growth_curves.png)\n"]
    if "skill_map.png" in files:
        page.append("![Skill descriptors and queries](skill_map.png)\n")
    page.append("## Notes\n\n" + "\n".join(f"- {n}" for n in notes) + "\n")
    page.append("## Runs\n\n" + "\n".join(f"- {_name(lb)}: " + ", ".join(a["runs"]) for lb, a in aggs.items())
                + "\n")
    (out / "report.md").write_text("\n".join(page))
    files["report.md"] = str(out / "report.md")
    result = {"stream": stream, "task_ids": task_ids, "backbone": backbone, "methods": aggs, "paired": paired,
              "files": files, "notes": notes}
    files["report.json"] = str(out / "report.json")
    (out / "report.json").write_text(json.dumps(result, indent=1, allow_nan=False))
    return result
