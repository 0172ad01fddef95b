"""Continual metrics (Final SR, FWT, BWT, growth) against hand computations and the paper's tables; the report."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from conquer_rl.continual.metrics import (StreamResult, aggregate_seeds, bwt, compute_metrics, final_sr, fwt,
                                          growth_curve, mean_std, prefix_metrics)
from conquer_rl.continual.report import load_paper_tables, pca_2d, write_report

# R[i, j] = SR on task j after training stage i (0-based; the paper's R_{i+1, j+1}).
R4 = np.array([[0.50, 0.20, 0.10, 0.00],
               [0.40, 0.80, 0.30, 0.10],
               [0.30, 0.70, 0.90, 0.20],
               [0.25, 0.60, 0.85, 1.00]])
B4 = np.array([0.10, 0.10, 0.05, 0.00])


def test_hand_computed_4x4():
    # Final SR = mean of the last row = (0.25 + 0.60 + 0.85 + 1.00) / 4 = 2.70 / 4
    assert final_sr(R4) == pytest.approx(0.675, abs=1e-12)
    # FWT = 2/(T(T-1)) * sum_{i<j} (R[i,j] - b[j]), T = 4 -> 2/12 = 1/6; the six upper-triangle terms:
    #   (0,1) 0.20-0.10 = 0.10   (0,2) 0.10-0.05 = 0.05   (0,3) 0.00-0.00 = 0.00
    #   (1,2) 0.30-0.05 = 0.25   (1,3) 0.10-0.00 = 0.10   (2,3) 0.20-0.00 = 0.20     sum = 0.70
    assert fwt(R4, B4) == pytest.approx(0.70 / 6, abs=1e-12)
    # BWT = 1/(T-1) * sum_{i<T-1} (R[T-1,i] - R[i,i]) = ((0.25-0.50) + (0.60-0.80) + (0.85-0.90)) / 3 = -0.50 / 3
    assert bwt(R4) == pytest.approx(-0.50 / 3, abs=1e-12)
    # G_i = 1/T sum_j R[i,j] (all tasks): 0.80/4, 1.60/4, 2.10/4, 2.70/4
    assert growth_curve(R4) == pytest.approx([0.20, 0.40, 0.525, 0.675], abs=1e-12)
    # the alternative "seen tasks only" curve: 0.5/1, 1.2/2, 1.9/3, 2.7/4
    assert growth_curve(R4, seen_only=True) == pytest.approx([0.5, 0.6, 1.9 / 3, 0.675], abs=1e-12)
    m = compute_metrics(R4.tolist(), B4.tolist())
    assert set(m) == {"final_sr", "fwt", "bwt", "growth"}
    assert all(type(m[k]) is float for k in ("final_sr", "fwt", "bwt"))
    assert m["fwt"] == pytest.approx(0.70 / 6) and m["bwt"] == pytest.approx(-0.5 / 3)


def test_an_unfinished_stream_reports_the_metrics_of_its_finished_prefix():
    # after 3 of R4's 4 stages: the 3-task stream of R4[:3, :3] and B4[:3] (the last column is never read)
    part = R4[:3].copy()
    part[:, 3] = [0.9, 0.9, 0.9]
    m = prefix_metrics(part, B4)
    # Final SR = (0.30 + 0.70 + 0.90) / 3; FWT = 2/6 * ((0.20-0.10) + (0.10-0.05) + (0.30-0.05)) = 0.40 / 3;
    # BWT = ((0.30-0.50) + (0.70-0.80)) / 2 = -0.15
    assert m == pytest.approx({"tasks": 3, "final_sr": 1.9 / 3, "fwt": 0.40 / 3, "bwt": -0.15}, abs=1e-12)
    with pytest.raises(ValueError, match="at least 2 tasks"):
        prefix_metrics(R4[:1], B4)


def test_fwt_uses_the_upper_triangle_only():
    # Changing old-task entries (j < i) and the diagonal leaves FWT unchanged; the transpose does not.
    R = R4.copy()
    R[np.tril_indices(4)] = 0.0
    assert fwt(R, B4) == pytest.approx(fwt(R4, B4))
    assert fwt(R4.T, B4) != pytest.approx(fwt(R4, B4))
    # forgetting-free matrix: last row == diagonal -> BWT exactly 0
    R = np.triu(np.full((3, 3), 0.5)) + np.tril(np.full((3, 3), 0.0), -1)
    R[2, :2] = np.diag(R)[:2]
    assert bwt(R) == 0.0


def test_final_protocol():
    m = compute_metrics([[0.5, 1.0]], [0.1, 0.2], protocol="final")
    assert m == {"final_sr": 0.75, "fwt": None, "bwt": None, "growth": [0.75]}


def test_paper_per_task_table_reproduces_column_means():
    t = load_paper_tables()
    pt = t["per_task_final_sr"]
    assert len(pt["tasks"]) == 14 and all(len(pt["values"][k]) == 8 for k in pt["tasks"])
    A = np.array([pt["values"][k] for k in pt["tasks"]]) / 100.0
    for c, name in enumerate(pt["methods"]):
        R = np.zeros((14, 14))
        R[-1] = A[:, c]  # the per-task final SR is the last row of R
        assert round(100 * final_sr(R), 1) == pt["column_means_rounded"][name], name
    means = {n: round(100 * final_sr(np.tile(A[:, c], (14, 1))), 1) for c, n in enumerate(pt["methods"])}
    # the means the paper's text prints: abstract / ablation table 95.6 (Conquer), 89.2 (Scratch); EWC 95.6 - 8.8
    assert means["Conquer"] == 95.6 and means["Scratch"] == 89.2 and means["EWC"] == pytest.approx(95.6 - 8.8)
    assert t["ablation"]["methods"]["Conquer"]["final_sr"] == 95.6
    assert t["main_results"]["methods"]["Conquer"]["fwt"] == 11.3


def test_mean_std_over_seeds():
    ms = mean_std([0.90, 0.95, 1.00])
    # mean 0.95; sample std = sqrt((0.05^2 + 0 + 0.05^2) / (3 - 1)) = 0.05 (the population std would be 0.0408)
    assert ms["mean"] == pytest.approx(0.95) and ms["std"] == pytest.approx(0.05) and ms["n"] == 3
    assert mean_std([0.3]) == {"mean": 0.3, "std": None, "n": 1}
    assert mean_std([None, None]) == {"mean": None, "std": None, "n": 0}
    agg = aggregate_seeds([{"final_sr": 0.9, "fwt": 0.1, "bwt": 0.0, "growth": [0.2, 0.9], "R": [[.2, .2], [.8, 1.]]},
                           {"final_sr": 1.0, "fwt": 0.2, "bwt": None, "growth": [0.4, 1.0], "R": [[.4, .4], [1., 1.]]}])
    assert agg["final_sr"]["mean"] == pytest.approx(0.95) and agg["final_sr"]["std"] == pytest.approx(math.sqrt(0.005))
    assert agg["bwt"] == {"mean": 0.0, "std": None, "n": 1}
    assert agg["growth"]["mean"] == pytest.approx([0.3, 0.95])
    assert agg["growth"]["std"] == pytest.approx([math.sqrt(0.02), math.sqrt(0.005)])
    assert agg["per_task"]["mean"] == pytest.approx([0.9, 1.0])


@pytest.mark.parametrize("R, b, match", [
    ([[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]], [0.1, 0.1, 0.1], r"square.*\(2, 3\)"),
    ([[0.5, 1.2], [0.5, 0.5]], [0.1, 0.1], r"R\[0, 1\] = 1.2 is outside \[0, 1\]"),
    ([[50.0, 10.0], [60.0, 70.0]], [0.1, 0.1], r"R\[0, 0\] = 50.0 .*percentage"),
    ([[0.5, -0.1], [0.5, 0.5]], [0.1, 0.1], r"R\[0, 1\] = -0.1"),
    ([[0.5, float("nan")], [0.5, 0.5]], [0.1, 0.1], r"R\[0, 1\].*not a finite"),
    ([[0.5, 0.5], [0.5, 0.5]], [0.1, 0.1, 0.1], r"b has 3 entries but R has 2 tasks"),
    ([[0.5, 0.5], [0.5, 0.5]], [0.1, 1.5], r"b\[1\] = 1.5 is outside"),
    ([0.5, 0.5], [0.1, 0.1], r"2-D"),
    ([[0.5]], [0.1], r"at least 2 tasks"),
])
def test_bad_inputs_name_the_problem(R, b, match):
    with pytest.raises(ValueError, match=match):
        compute_metrics(R, b)


def test_stream_result_schema(tmp_path):
    d = {"stream": "s", "method": "conquer", "seed": 0, "budget": 10, "card": "cpu", "task ids": ["a", "b"],
         "R": [[0.5, 0.2], [0.5, 0.9]], "b": [0.1, 0.1], "elapsed_s": 3.0}
    r = StreamResult.from_dict(d).with_metrics()
    assert r.task_ids == ["a", "b"] and r.extra == {"elapsed_s": 3.0}
    assert r.final_sr == pytest.approx(0.7) and r.fwt == pytest.approx(0.1) and r.bwt == pytest.approx(0.0)
    out = r.to_dict()
    for k in ("stream", "method", "seed", "budget", "card", "task_ids", "R", "b", "final_sr", "fwt", "bwt", "growth"):
        assert k in out
    (tmp_path / "summary.json").write_text(json.dumps(out))
    assert StreamResult.load(tmp_path).fwt == pytest.approx(0.1)
    with pytest.raises(ValueError, match=r"missing required key\(s\) \['R'\]"):
        StreamResult.from_dict({k: v for k, v in d.items() if k != "R"})
    with pytest.raises(ValueError, match="R has 2 columns but task_ids has 3"):
        StreamResult.from_dict({**d, "task ids": ["a", "b", "c"]})
    part = StreamResult.from_dict({**d, "R": [[0.5, 0.2]]}).with_metrics()  # unfinished: growth only
    assert not part.finished and part.final_sr is None and part.growth == pytest.approx([0.35])


# ------------------------------------------------------------------------------------------------ report
TASKS3 = ["t-flat", "t-rough", "t-tri"]
B3 = [0.1, 0.2, 0.2]
RUNS = {
    # conquer seed 0: final (0.8+0.9+1.0)/3 = 0.9; FWT 1/3((.3-.2)+(.2-.2)+(.4-.2)) = 0.1; BWT ((.8-.8)+(.9-.9))/2 = 0
    ("conquer", 0): [[0.8, 0.3, 0.2], [0.8, 0.9, 0.4], [0.8, 0.9, 1.0]],
    # conquer seed 1: final 1.0; FWT 1/3((.4-.2)+(.3-.2)+(.5-.2)) = 0.2; BWT 0
    ("conquer", 1): [[1.0, 0.4, 0.3], [1.0, 1.0, 0.5], [1.0, 1.0, 1.0]],
    # finetune seed 0: final (0.2+0.5+1.0)/3 = 0.5667; FWT 1/3(.1+0+.2) = 0.1; BWT ((.2-.8)+(.5-.9))/2 = -0.5
    ("finetune", 0): [[0.8, 0.3, 0.2], [0.4, 0.9, 0.4], [0.2, 0.5, 1.0]],
}


def _write_runs(root: Path, descriptors: bool = True) -> list[Path]:
    dirs = []
    for (method, seed), R in RUNS.items():
        d = root / f"{method}_s{seed}"
        d.mkdir(parents=True)
        s = {"stream": "toy3", "method": method, "seed": seed, "budget": 20, "card": "cpu", "task_ids": TASKS3,
             "R": R, "b": B3}
        if descriptors and method == "conquer" and seed == 0:
            s["descriptors"] = {"s1": [1.0, 0.0, 0.0, 0.1], "s2": [0.0, 1.0, 0.0, 0.2], "s3": [0.0, 0.0, 1.0, 0.3]}
            s["queries"] = {t: [0.9 * (i == 0), 0.9 * (i == 1), 0.9 * (i == 2), 0.0] for i, t in enumerate(TASKS3)}
        (d / "summary.json").write_text(json.dumps(StreamResult.from_dict(s).with_metrics().to_dict()))
        dirs.append(d)
    return dirs


def test_report_tables_and_figures(tmp_path):
    dirs = _write_runs(tmp_path / "runs")
    res = write_report(dirs, tmp_path / "rep")
    for f in ("main_results.md", "main_results.csv", "per_task_final_sr.md", "per_task_final_sr.csv",
              "growth_curves.png", "final_sr_bar.png", "skill_map.png", "report.md", "report.json"):
        p = tmp_path / "rep" / f
        assert p.is_file() and p.stat().st_size > 0, f
        if f.endswith(".png"):
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    main = (tmp_path / "rep" / "main_results.md").read_text()
    # conquer: final (0.9, 1.0) -> 95.0 +- sqrt(2 * 0.05^2) = 7.07; FWT (0.1, 0.2) -> 15.0 +- 7.1; BWT 0.0 +- 0.0
    assert "| Conquer | 2 | 20 | 95.0 ± 7.1 | 15.0 ± 7.1 | 0.0 ± 0.0 |" in main
    assert "| Fine-tune | 1 | 20 | 56.7 | 10.0 | -50.0 |" in main
    assert main.index("Conquer") < main.index("Fine-tune")
    per = (tmp_path / "rep" / "per_task_final_sr.md").read_text()
    assert "| `t-flat` | 90.0 | 20.0 | 10.0 |" in per  # conquer (0.8+1.0)/2, finetune 0.2, backbone 0.1
    assert "| `t-rough` | 95.0 | 50.0 | 20.0 |" in per
    assert "| **Mean** | **95.0** | **56.7** | **16.7** |" in per
    rows = list(csv.DictReader(open(tmp_path / "rep" / "main_results.csv")))
    assert [r["method"] for r in rows] == ["conquer", "finetune"]
    assert float(rows[0]["final_sr_mean"]) == pytest.approx(95.0) and float(rows[0]["fwt_std"]) == pytest.approx(
        100 * math.sqrt(0.005), abs=1e-3)
    assert rows[1]["final_sr_std"] == ""
    c = res["methods"]["conquer"]
    # G per seed: s0 (1.3/3, 2.1/3, 2.7/3), s1 (1.7/3, 2.5/3, 3.0/3) -> mean (1.5/3, 2.3/3, 2.85/3)
    assert c["seeds"] == [0, 1] and c["growth"]["mean"] == pytest.approx([0.5, 2.3 / 3, 0.95])
    assert json.loads((tmp_path / "rep" / "report.json").read_text())["methods"]["finetune"]["bwt"]["mean"] == -0.5


def test_report_shows_an_unfinished_runs_matrix_so_far(tmp_path):
    """An unfinished run gets its rows of R and b (progress.md/.csv, and a section of report.md) with its own
    task's entry in bold and the prefix metrics by hand: R[:, :2] = [[.8, .3], [.8, .9]], b = (.1, .2): Final SR
    (.8 + .9)/2 = 85.0%, FWT .3 - .2 = +10.0%, BWT .8 - .8 = 0. A report of finished runs has no such file."""
    d = tmp_path / "runs" / "conquer_s0"
    d.mkdir(parents=True)
    s = {"stream": "toy3", "method": "conquer", "seed": 0, "budget": 20, "card": "cpu", "task_ids": TASKS3,
         "R": RUNS[("conquer", 0)][:2], "b": B3}
    (d / "summary.json").write_text(json.dumps(StreamResult.from_dict(s).with_metrics().to_dict()))
    res = write_report([d], tmp_path / "rep")
    md = (tmp_path / "rep" / "progress.md").read_text()
    assert "2 of 3 stages finished" in md
    assert "| b (zero-shot) | 10.0 | 20.0 | 20.0 |" in md
    assert "| 00 `t-flat` | **80.0** | 30.0 | 20.0 |" in md and "| 01 `t-rough` | 80.0 | **90.0** | 40.0 |" in md
    assert "Final SR 85.0%, FWT +10.0%, BWT +0.0%." in md
    assert md in (tmp_path / "rep" / "report.md").read_text() and res["files"]["progress.csv"]
    rows = list(csv.reader(open(tmp_path / "rep" / "progress.csv")))
    assert rows[0] == ["run", "row"] + TASKS3 and rows[2][1:] == ["00-t-flat", "80.0000", "30.0000", "20.0000"]
    write_report(_write_runs(tmp_path / "done"), tmp_path / "rep2")
    assert not (tmp_path / "rep2" / "progress.md").exists()
    begun = tmp_path / "runs" / "ewc_s0"  # a run begun on the device with no stage finished: a note, not an error
    begun.mkdir()
    (begun / "summary.json").write_text(json.dumps({**s, "method": "ewc", "R": []}))
    res = write_report([tmp_path / "runs"], tmp_path / "rep3")
    assert list(res["methods"]) == ["conquer"] and any("no finished stage yet; left out" in n for n in res["notes"])
    with pytest.raises(ValueError, match="has a finished stage"):
        write_report([begun], tmp_path / "rep4")


def test_report_pairs_each_method_with_conquer_on_shared_seeds(tmp_path):
    """Conquer's Final SR minus the method's per shared seed, with a paired t-test checked by hand; fine-tune, which
    shares one seed only, gets no row; random's seed 2 (no Conquer run) is left out of its pairs."""
    dirs = _write_runs(tmp_path / "runs", descriptors=False)
    for seed, last in ((0, [0.6, 0.9, 0.9]), (1, [0.8, 0.8, 0.8]), (2, [0.0, 0.0, 0.0])):  # final 0.8, 0.8, 0.0
        d = tmp_path / "runs" / f"random_s{seed}"
        d.mkdir()
        R = [row[:] for row in RUNS[("conquer", 0)][:2]] + [last]
        s = {"stream": "toy3", "method": "random", "seed": seed, "budget": 20, "task_ids": TASKS3, "R": R, "b": B3}
        (d / "summary.json").write_text(json.dumps(StreamResult.from_dict(s).with_metrics().to_dict()))
        dirs.append(d)
    res = write_report(dirs, tmp_path / "rep")
    assert set(res["paired"]) == {"random"}
    pr = res["paired"]["random"]
    # margins 0.9 - 0.8 and 1.0 - 0.8: mean 0.15, std 0.1/sqrt(2); t = 0.15 / (std / sqrt(2)) = 3 on 1 d.o.f., whose
    # two-sided p is 1 - 2 arctan(3) / pi (the Cauchy CDF)
    assert pr["seeds"] == [0, 1] and pr["margins"] == pytest.approx([0.1, 0.2])
    assert pr["mean"] == pytest.approx(0.15) and pr["std"] == pytest.approx(0.1 / math.sqrt(2))
    assert pr["t"] == pytest.approx(3.0) and pr["p"] == pytest.approx(1 - 2 * math.atan(3) / math.pi)
    md = (tmp_path / "rep" / "paired.md").read_text()
    assert "| Random | 0 1 | +10.0 +20.0 | 15.0 ± 7.1 | 3.00 | 0.205 |" in md
    assert "Fine-tune" not in md and md in (tmp_path / "rep" / "report.md").read_text()


def test_report_lists_each_methods_runs_in_seed_order(tmp_path):
    """Runs come in path order (a directory of `conquer-s10`, `conquer-s2` ... sorts s10 first); the report lists
    them by seed, so the committed reports do not change with how their run directories are named or passed."""
    dirs = _write_runs(tmp_path / "runs", descriptors=False)
    res = write_report(list(reversed(dirs)), tmp_path / "rep")
    assert res["methods"]["conquer"]["seeds"] == [0, 1]
    assert res["methods"]["conquer"]["runs"] == [str(d / "summary.json") for d in dirs[:2]]
    rows = {r["method"]: r for r in csv.DictReader(open(tmp_path / "rep" / "main_results.csv"))}
    assert rows["conquer"]["seeds"] == "0 1"


def test_report_without_descriptors_and_from_a_parent_dir(tmp_path):
    _write_runs(tmp_path / "runs", descriptors=False)
    (tmp_path / "runs" / "conquer_s0" / "stage_01").mkdir()
    (tmp_path / "runs" / "conquer_s0" / "stage_01" / "summary.json").write_text('{"task": "t-flat"}')  # not a stream
    res = write_report([tmp_path / "runs"], tmp_path / "rep")
    assert not (tmp_path / "rep" / "skill_map.png").exists()
    assert any(n.startswith("no skill map") for n in res["notes"])
    assert res["methods"]["conquer"]["final_sr"]["n"] == 2


def test_report_map_from_library_dir(tmp_path):
    torch = pytest.importorskip("torch")
    from conquer_rl.library import SkillLibrary

    lib = SkillLibrary(tmp_path / "lib", "test-only-vectors", dim=4, tau=1e-6)
    rng = np.random.default_rng(0)
    for i, t in enumerate(TASKS3):
        x = rng.normal(size=(2, 4)).astype(np.float32)
        lib.insert({"w": torch.zeros(2)}, {"task_id": t}, x / np.linalg.norm(x, axis=1, keepdims=True), [t] * 2)
    d = tmp_path / "run"
    d.mkdir()
    s = {"stream": "toy3", "method": "conquer", "seed": 0, "task_ids": TASKS3, "R": RUNS[("conquer", 0)], "b": B3,
         "library": "../lib", "queries": {t: [0.1, 0.2, 0.3, 0.4 + i] for i, t in enumerate(TASKS3)}}
    (d / "summary.json").write_text(json.dumps(s))
    res = write_report([d], tmp_path / "rep")
    assert (tmp_path / "rep" / "skill_map.png").is_file()
    assert any("3 descriptors from library" in n for n in res["notes"])


def test_report_reproduces_paper_column_means(tmp_path):
    pt = load_paper_tables()["per_task_final_sr"]
    names = load_paper_tables()["method_names"]
    A = np.array([pt["values"][k] for k in pt["tasks"]]) / 100.0
    b = A[:, pt["methods"].index("Backbone")].tolist()
    dirs = []
    for c, m in enumerate(pt["methods"][:-1]):
        d = tmp_path / names[m]
        d.mkdir()
        (d / "summary.json").write_text(json.dumps({"stream": "canonical14", "method": names[m], "seed": 0,
                                                    "task_ids": pt["tasks"], "R": [A[:, c].tolist()], "b": b,
                                                    "protocol": "final"}))
        dirs.append(d)
    write_report(dirs, tmp_path / "rep")
    per = (tmp_path / "rep" / "per_task_final_sr.md").read_text()
    mean_row = [ln for ln in per.splitlines() if ln.startswith("| **Mean**")][0]
    cells = [x.strip().strip("*") for x in mean_row.strip("|").split("|")][1:]
    header = [ln for ln in per.splitlines() if ln.startswith("| Task")][0]
    cols = [x.strip().replace(" (%)", "") for x in header.strip("|").split("|")][1:]
    got = dict(zip(cols, cells))
    for m, v in pt["column_means_rounded"].items():
        if m in ("note", "stated_in_text"):
            continue
        assert got[m] == f"{v:.1f}", (m, got)
    main = (tmp_path / "rep" / "main_results.md").read_text()
    assert "| Conquer | 1 | — | 95.6 | — | — |" in main
    assert "`1d-cube-flat` | 99.5 | 93.2 | 94.9 | 71.1 | 100.0 | 99.2 | 97.7 | 68.0 |" in per


def test_pca_2d():
    X = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0.1, 0], [0, -0.1, 0]])
    Y = pca_2d(X)
    assert Y.shape == (4, 2)
    assert np.allclose(np.abs(Y[:, 0]), [1, 1, 0, 0]) and np.allclose(np.abs(Y[:, 1]), [0, 0, 0.1, 0.1])


def test_result_json_keeps_number_lists_on_one_line(tmp_path):
    from conquer_rl.train import write_json

    long_ids = [f"task-{k:02d}-with-a-long-name" for k in range(6)]  # 186 characters as one line
    data = {"R": [[0.5, 1.0], [0.25, None]], "queries": {"t0": [0.1, -2e-07, 3]}, "task_ids": long_ids,
            "eval_routes": {"0": ["s0001", None]}, "e": []}
    write_json(tmp_path / "s.json", data)
    text = (tmp_path / "s.json").read_text()
    assert json.loads(text) == data
    assert '    [0.5, 1.0],\n    [0.25, null]\n' in text  # R reads as a matrix, one row per line
    assert '"t0": [0.1, -2e-07, 3]' in text and '"0": ["s0001", null]' in text  # a short row of ids: one line
    assert '"task_ids": [\n    "task-00-with-a-long-name",\n' in text and not (tmp_path / "s.json.tmp").exists()


ROOT = Path(__file__).resolve().parents[1]
CPU_RESULTS = sorted(p for p in (ROOT / "results/cpu").iterdir() if (p / "report").is_dir())


@pytest.mark.parametrize("results", CPU_RESULTS, ids=lambda p: p.name)
def test_the_committed_cpu_reports_match_their_runs(results, tmp_path):
    """Each committed report under results/cpu is what `conquer report` writes from the committed runs beside it,
    so adding a seed without regenerating the report (or editing a table by hand) fails here."""
    write_report([results], tmp_path)  # find_summaries picks the run directories; report/ holds no summary.json
    for name in ("main_results.md", "main_results.csv", "per_task_final_sr.md", "per_task_final_sr.csv",
                 "paired.md", "paired.csv"):
        assert (tmp_path / name).read_text() == (results / "report" / name).read_text(), f"{results.name}/{name}"


def test_the_routing_table_quotes_the_committed_report():
    """docs/cpu_streams.md's 14-task routing table (semantic vs random) carries the committed report's Final SR cells,
    one per seed, and the README's summary quotes the same means."""
    with open(ROOT / "results/cpu/canonical14-point-mini/report/main_results.csv") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    doc = (ROOT / "docs/cpu_streams.md").read_text().splitlines()
    readme = " ".join((ROOT / "README.md").read_text().split())
    for label, prefix in (("conquer", "| semantic (`conquer`) |"), ("random", "| random (`random`) |")):
        r = rows[label]
        cell = f"{float(r['final_sr_mean']):.1f} ± {float(r['final_sr_std']):.1f}"  # the CSV is in percent
        line = next(x for x in doc if x.startswith(prefix))
        assert cell in line, f"cpu_streams.md's {label} row {line!r} lacks the report's Final SR {cell}"
        per_seed = line.rstrip(" |").rsplit("|", 1)[-1].split("/")
        assert len(per_seed) == int(r["n"]), f"cpu_streams.md's {label} row lists {len(per_seed)} seeds"
        assert f"{cell}%" in readme, f"the README's CPU-streams summary lacks {label}'s {cell}%"


def test_the_backtest_table_quotes_the_committed_backtests():
    """docs/cpu_streams.md's 14-task backtest table lists, seed by seed, the embedding-only hits of each committed
    `conquer-sN/backtest_{project,heldout}.json`, and says "100% in all" with embedding + facts only when it is."""
    runs = ROOT / "results/cpu/canonical14-point-mini"
    seeds = sorted(int(p.name.removeprefix("conquer-s")) for p in runs.glob("conquer-s*"))
    doc = (ROOT / "docs/cpu_streams.md").read_text().splitlines()
    for queries in ("project", "heldout"):
        found = [json.loads((runs / f"conquer-s{s}/backtest_{queries}.json").read_text()) for s in seeds]
        line = next(x for x in doc if x.startswith(f"| `{queries}.tsv` |"))
        _, embedding_cell, facts_cell, _ = line.split("|")[1:]
        quoted = [part.strip().split(" ")[0] for part in embedding_cell.split(" / ")]
        assert quoted == [f"{b['hits']}/{b['total']}" for b in found], f"cpu_streams.md's {queries} row {line!r}"
        assert all(b["facts_hits"] == b["total"] for b in found) == ("100% in all" in facts_cell), facts_cell


def test_the_readme_headline_quotes_the_committed_results():
    """The README's "Results at a glance" quotes the committed runs: the GPU `conquer` stream's metrics, each unfinished
    baseline's metrics over its finished stages beside `conquer`'s over the same tasks, and the CPU demo table's
    means. A new stage or a rerun that changes a figure fails here until the README says it."""
    readme = " ".join((ROOT / "README.md").read_text().split())
    gpu = ROOT / "results/gpu"
    conquer = StreamResult.load(gpu / "canonical14-conquer-std03-s0").with_metrics()
    assert f"| this stream (one seed) | {100 * conquer.final_sr:.1f}% | {100 * conquer.fwt:+.1f}% |" in readme
    for name, label in (("canonical14-finetune-std03-s0", "`finetune`"),
                        ("canonical14-ewc-lam0.01-std03-s0", "`ewc` (lambda 0.01)")):
        run = StreamResult.load(gpu / name)
        k = len(run.R)
        own, same_tasks = prefix_metrics(run.R, run.b), prefix_metrics(conquer.R[:k], conquer.b)
        theirs = f"{100 * own['final_sr']:.1f}% | {100 * own['fwt']:+.1f}% | {100 * own['bwt']:+.1f}%"
        ours = (f"{100 * same_tasks['final_sr']:.1f}%, {100 * same_tasks['fwt']:+.1f}%, "
                f"{100 * same_tasks['bwt']:.1f}")
        assert f"| {label} | {k} of {len(run.task_ids)} " in readme, f"the README's {label} row lacks {k} stages"
        assert f"| {theirs} | {ours} |" in readme, f"the README's {label} row lacks {theirs} | {ours}"
    with open(ROOT / "results/cpu/point-mini-stop53/report/main_results.csv") as f:
        demo = {r["method"]: r for r in csv.DictReader(f)}
    assert f"seeds 0-{int(demo['conquer']['n']) - 1} (`results/cpu/point-mini-stop53/`)" in readme
    for method, label in (("conquer", "Conquer"), ("ewc", "EWC"), ("finetune", "Fine-tune")):
        r = demo[method]
        assert f"{label} {float(r['final_sr_mean']):.1f} ± {float(r['final_sr_std']):.1f}%" in readme, label
    for method, label in (("multihead", "Multihead"), ("scratch", "Scratch"), ("random", "Random"),
                          ("multitask", "Multitask")):
        assert f"{label} {float(demo[method]['final_sr_mean']):.1f}" in readme, label
