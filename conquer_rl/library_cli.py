"""`conquer library ...`: inspect a skill library, retrieve by text, run the semantic-access backtest.

    conquer library [--library DIR] list [--json]
    conquer library [--library DIR] show ID [--json]
    conquer library [--library DIR] retrieve "TEXT" [--facts] [--json]
    conquer library [--library DIR] backtest [--queries FILE] [--scripted | --stream DIR [--device D] [--evaluate]] [--json]
    conquer library [--library DIR] build-scripted [--tasks ID ...]
    conquer library calibrate [--repeats N] [--json]

`register(subparsers)` adds the command to the `conquer` parser; `run(args)` executes it. Heavy imports
(sentence-transformers, torch) happen inside the commands.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

DEFAULT_LIBRARY = os.environ.get("CONQUER_LIBRARY", "skill_library")


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("library", help="inspect a skill library, retrieve by text, run the backtest",
                              description="Skill library: list / show / retrieve / backtest (see docs/library.md).")
    p.add_argument("--library", default=DEFAULT_LIBRARY,
                   help=f"library directory (default: $CONQUER_LIBRARY or {DEFAULT_LIBRARY!r})")
    sub = p.add_subparsers(dest="library_command", required=True)

    s = sub.add_parser("list", help="list the entries")
    s.add_argument("--json", action="store_true")
    s = sub.add_parser("show", help="one entry: facts, metadata, history, descriptions")
    s.add_argument("id", help="skill id (see `conquer library list`)")
    s.add_argument("--json", action="store_true")
    s = sub.add_parser("retrieve", help="nearest skill centroid to a text query")
    s.add_argument("text", help='pre-execution instruction, e.g. "Two robot dogs on rough terrain push a cuboid"')
    s.add_argument("--facts", action="store_true", help="restrict to entries whose robot count / shape / terrain "
                                                        "agree with the facts parsed from the text")
    s.add_argument("--top", type=int, default=5, help="how many ranked entries to print")
    s.add_argument("--json", action="store_true")
    s = sub.add_parser("backtest", help="semantic-access backtest: route task queries to centroids")
    s.add_argument("--queries", default=None, help="task_id<TAB>query file (default: the project's 42 queries)")
    s.add_argument("--scripted", action="store_true",
                   help="run on a fresh library built from scripted rollouts of the 14 tasks (in a temp directory)")
    s.add_argument("--stream", default=None, metavar="DIR",
                   help="run on the library of the stream run in DIR (a finished or partial one): the queries of "
                        "tasks it has not trained are left out, and each miss shows the SRs the stream measured")
    s.add_argument("--evaluate", action="store_true",
                   help="with --stream: simulate the misses' SR pairs the stream never ran (its episodes and seed; "
                        "added to its evals.json) instead of leaving them empty")
    s.add_argument("--device", default=None,
                   help="with --stream: the misses' SRs measured on this device instead of the run's (e.g. cpu for a "
                        "GPU run), from evals-DEVICE.json, the memo `conquer transfer --device` fills; with "
                        "--evaluate the pairs it lacks are simulated there")
    s.add_argument("--json", action="store_true", help="print hits, total and the misses as JSON")
    s = sub.add_parser("build-scripted", help="create --library from FactsDescriber texts of scripted rollouts")
    s.add_argument("--tasks", nargs="*", default=None, help="task ids (default: the 14 canonical tasks)")
    s.add_argument("--seed", type=int, default=0)
    s = sub.add_parser("calibrate", help="measure the centroid distances that bound the duplicate gate tau")
    s.add_argument("--repeats", type=int, default=3, help="independent re-descriptions per task")
    s.add_argument("--json", action="store_true")
    p.set_defaults(func=run)
    return p


def _embedder_for(name: str | None):
    from .semantics.embedder import get_embedder

    return get_embedder(name)


def _open(args):
    from .library import SkillLibrary

    return SkillLibrary.open(args.library)


def _cmd_list(args) -> int:
    lib = _open(args)
    rows = [e.summary() for e in lib.entries()]
    if args.json:
        print(json.dumps({"library": str(lib.path), "embedder": lib.embedder_name, "dim": lib.dim, "tau": lib.tau,
                          "entries": rows}, indent=1))
        return 0
    print(f"library {lib.path}  embedder {lib.embedder_name} (dim {lib.dim})  tau {lib.tau:g}  {len(rows)} skills")
    print(f"{'id':8s} {'task':22s} {'rev':>3s} {'n':>1s} {'shape':9s} {'terrain':7s} {'K':>3s} {'upd':>3s}")
    for r in rows:
        f = r["facts"]
        print(f"{r['id']:8s} {str(r['task_id']):22s} {r['revision']:3d} {str(f.get('num_robots', '?')):>1s} "
              f"{str(f.get('shape', '?')):9s} {str(f.get('terrain', '?')):7s} {r['num_descriptions']:3d} "
              f"{r['updates']:3d}")
    return 0


def _cmd_show(args) -> int:
    lib = _open(args)
    e = lib.get(args.id)
    texts = lib.load_texts(e.id)
    out = {**e.summary(), "dir": e.dir, "files": e.files, "metadata": e.metadata, "texts": texts}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    for k in ("id", "task_id", "revision", "facts", "num_descriptions", "parent_skill", "dir"):
        print(f"{k:17s} {out[k]}")
    meta = {k: v for k, v in e.metadata.items() if k not in ("task", "history")}
    print("metadata         ", json.dumps(meta, sort_keys=True))
    print("history:")
    for h in e.metadata.get("history", []):
        print("  ", json.dumps(h, sort_keys=True))
    print("descriptions:")
    for t in texts:
        print("  ", t)
    return 0


def _cmd_retrieve(args) -> int:
    from .semantics.text import parse_task_facts

    lib = _open(args)
    emb = _embedder_for(lib.embedder_name)
    q = emb.embed([args.text])[0]
    facts = parse_task_facts(args.text) if args.facts else {}
    ranked = lib.rank(q, where=facts) if facts else []
    fallback = bool(facts) and not ranked
    if not ranked:
        ranked = lib.rank(q)
    if not ranked:
        print(f"conquer library: library {lib.path} is empty", file=sys.stderr)
        return 2
    best, d = ranked[0]
    out = {"query": args.text, "skill": best.id, "task_id": best.task_id, "distance": d, "parsed_facts": facts,
           "facts_fallback": fallback,
           "ranking": [{"skill": e.id, "task_id": e.task_id, "distance": x} for e, x in ranked[:args.top]]}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{best.id}  {best.task_id}  L2 {d:.4f}" + (f"  (facts {facts})" if facts else ""))
    for r in out["ranking"][1:]:
        print(f"  {r['skill']}  {r['task_id']}  L2 {r['distance']:.4f}")
    return 0


def _cmd_backtest(args) -> int:
    import tempfile

    from .backtest import PROJECT_QUERIES, build_scripted_library, run_backtest

    queries = args.queries or str(PROJECT_QUERIES)
    if (args.evaluate or args.device) and not args.stream:
        raise SystemExit("--evaluate and --device need --stream DIR (the evaluations use the stream's backbone, "
                         "episodes and seed)")
    if args.scripted:
        emb = _embedder_for(None)
        with tempfile.TemporaryDirectory(prefix="conquer-scripted-lib-") as d:
            lib, _ = build_scripted_library(d, emb)
            rep = run_backtest(lib, emb, queries)
            rep.library = "<scripted rollouts of the 14 canonical tasks>"
    elif args.stream:
        from conquer_sim import quiet_warp

        from .continual.stream import Stream

        quiet_warp()  # --evaluate simulates: Warp's banner and load lines would break the JSON on stdout
        stream = Stream.open(args.stream, log=lambda m: print(m, file=sys.stderr))  # stdout may be the JSON
        if args.device:
            stream.evaluate_on(args.device)
        if args.evaluate and stream.cfg.device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise SystemExit(f"--evaluate: {args.stream} is a CUDA stream; simulate its pairs on a GPU machine")
        emb = _embedder_for(stream.library.embedder_name)
        lookup = (lambda src, tgt: stream.measured_sr(src, tgt, simulate=True)) if args.evaluate else stream.measured_sr
        rep = run_backtest(stream.library, emb, queries, sr_lookup=lookup, partial=True)
    else:
        lib = _open(args)
        emb = _embedder_for(lib.embedder_name)
        rep = run_backtest(lib, emb, queries)
    if args.json:
        d = rep.to_dict()
        print(json.dumps({k: d[k] for k in ("queries_file", "embedder", "library", "hits", "total", "misses",
                                            "facts_hits", "facts_misses", "skipped_tasks")}, indent=1))
        return 0
    print(rep.table())
    for routing in ("embedding", "facts"):
        for m in rep.misses(routing):
            print(f"miss ({routing}): {m['task_id']} -> {m['retrieved_task']} (L2 {m['distance']:.3f}, own "
                  f"{m['own_distance']:.3f}; SR retrieved/own: {m['sr_retrieved_on_target']}/{m['sr_own']}): "
                  f"{m['query']}")
    return 0


def _cmd_build_scripted(args) -> int:
    from .backtest import build_scripted_library

    emb = _embedder_for(None)
    lib, results = build_scripted_library(args.library, emb, task_ids=args.tasks, seed=args.seed)
    for r in results:
        d = "-" if r.distance is None else f"{r.distance:.3f}"
        print(f"{r.action:6s} {r.entry_id}  nearest {r.nearest_id}  L2 {d}  (tau {r.tau:g})")
    print(f"{len(lib)} skills in {lib.path}")
    return 0


def _cmd_calibrate(args) -> int:
    from .backtest import measure_distances
    from .library import DEFAULT_TAU

    emb = _embedder_for(None)
    m = measure_distances(emb, repeats=args.repeats)
    m["library_default_tau"] = DEFAULT_TAU.get(emb.name)
    if args.json:
        print(json.dumps(m, indent=1))
        return 0
    r, b = m["redescription"], m["between_tasks"]
    print(f"embedder {m['embedder']}, K={m['K']}, {m['repeats']} re-descriptions per task")
    print(f"re-description centroid L2: max {r['max']:.4f}  mean {r['mean']:.4f}")
    print(f"between-task centroid L2:   min {b['min']:.4f} ({' / '.join(b['min_pair'])})  median {b['median']:.4f}")
    for k, v in m["between_tasks_by_difference"].items():
        print(f"  differ in {k:20s} min {v['min']:.4f}  mean {v['mean']:.4f}  max {v['max']:.4f}")
    print(f"tau must lie in ({r['max']:.4f}, {b['min']:.4f}); library default: {m['library_default_tau']}")
    return 0


_COMMANDS = {"list": _cmd_list, "show": _cmd_show, "retrieve": _cmd_retrieve, "backtest": _cmd_backtest,
             "build-scripted": _cmd_build_scripted, "calibrate": _cmd_calibrate}


def run(args) -> int:
    from .backtest import BacktestError
    from .library import LibraryError
    from .semantics.describer import DescriberError
    from .semantics.embedder import EmbedderError

    try:
        return _COMMANDS[args.library_command](args)
    except (LibraryError, BacktestError, EmbedderError, DescriberError) as e:
        print(f"conquer library: {e}", file=sys.stderr)
        return 2
    except KeyError as e:
        print(f"conquer library: {e.args[0]}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (`python -m conquer_rl.library_cli ...`) until the lead wires it into `conquer`."""
    parser = argparse.ArgumentParser(prog="conquer")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
