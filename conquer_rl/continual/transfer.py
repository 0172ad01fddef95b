"""The paper's leave-one-out transfer study: for each target task, remove its own skill, rank the other skills by
the semantic distance from the target's pre-execution query to their descriptors, and evaluate every candidate's
zero-shot SR on the target; report the top-k candidates' mean SR against the rest."""

from __future__ import annotations

import json
from pathlib import Path

from ..train import write_json
from .stream import Stream, device_tag


def leave_one_out(stream_dir, top_k: int = 3, log=print, device: str | None = None,
                  targets: list[str] | None = None) -> dict:
    """Run the study on a stream directory (its trained tasks: every task of a finished one); writes and returns
    `transfer.json`'s content. `device` other than the run's evaluates there, memoised apart (`Stream.evaluate_on`),
    into `transfer-<device>.json`; `targets` limits the study to those tasks (a long study done in parts: each
    evaluation is memoised as it finishes, so a killed study loses none)."""
    stream = Stream.open(stream_dir, log=log)
    name = "transfer.json"
    if device and device != stream.cfg.device:
        stream.evaluate_on(device)
        name = f"transfer-{device_tag(device)}.json"
    st = stream.state
    own = st.get("entry_of_task", {})
    unknown = sorted(set(targets or ()) - set(own))
    if unknown:
        raise ValueError(f"--targets {unknown}: not trained tasks of {stream_dir} (trained: {sorted(own)})")
    lib = stream.library
    ranked = {task: [(e, d, str(stream.routing_file(e))) for e, d in lib.rank(stream.query(task)) if e.id != own[task]]
              for task in stream.cfg.tasks if task in own and (not targets or task in targets)}
    try:  # every candidate evaluated first, together: the stream's worker pool where it has one (GPU)
        stream.evaluate_many([(path, task) for task, cands in ranked.items() for _, _, path in cands])
    finally:
        stream.close()
    rows_of_targets = []
    for task, cands in ranked.items():
        rows = [{"entry": e.id, "source_task": e.task_id, "distance": float(d), "sr": stream.success_rate(path, task)}
                for e, d, path in cands]
        top, rest = rows[:top_k], rows[top_k:]
        mean = (lambda rs: sum(r["sr"] for r in rs) / len(rs) if rs else None)
        rows_of_targets.append({"task": task, "candidates": rows, "top_k_mean_sr": mean(top),
                                "rest_mean_sr": mean(rest)})
        log(f"[transfer] {task}: top-{top_k} SR {mean(top)}, rest {mean(rest)}")
    tops = [t["top_k_mean_sr"] for t in rows_of_targets if t["top_k_mean_sr"] is not None]
    rests = [t["rest_mean_sr"] for t in rows_of_targets if t["rest_mean_sr"] is not None]
    out = {"stream": stream.cfg.stream, "method": stream.cfg.method, "device": stream.cfg.device,
           "library_size": len(lib), "top_k": top_k, "targets": rows_of_targets,
           "top_k_mean_sr": sum(tops) / len(tops) if tops else None,
           "rest_mean_sr": sum(rests) / len(rests) if rests else None}
    write_json(Path(stream_dir) / name, out)
    return out


def format_transfer(result: dict) -> str:
    lines = [f"leave-one-out transfer ({result['method']}, top-{result['top_k']} by semantic distance)"]
    for t in result["targets"]:
        cands = ", ".join(f"{c['source_task']} d={c['distance']:.3f} SR={100 * c['sr']:.1f}%" for c in t["candidates"])
        lines.append(f"  {t['task']}: {cands}")
    fmt = (lambda v: "n/a" if v is None else f"{100 * v:.1f}%")
    lines.append(f"mean SR of the top-{result['top_k']}: {fmt(result['top_k_mean_sr'])}; "
                 f"of the rest: {fmt(result['rest_mean_sr'])}")
    return "\n".join(lines)
