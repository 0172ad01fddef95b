"""World-by-world comparison of two `fall_causes.py` runs from the same starts (the same task, world count and
seed, drawn on the CPU generator: a CPU run, or a CUDA run with `--host-draws`): how often each succeeded where the
other did not, and McNemar's exact two-sided p-value on those discordant worlds (binomial, p = 1/2). Given several
pairs, also the pooled counts over all their worlds (one test over every discordant world of the pairs).

    python benchmarks/paired_ends.py A.json B.json [A2.json B2.json ...] [--json OUT.json]
"""

import argparse
import json
from math import comb


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact p-value of `only_a` against `only_b` discordant pairs under p = 1/2."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(comb(n, i) for i in range(k + 1)) / 2 ** n)


def compare(a: dict, b: dict) -> dict:
    """Counts of (a's end, b's end) success agreement over the worlds of two runs of the same starts."""
    for key in ("task", "worlds", "seed"):
        if a[key] != b[key]:
            raise SystemExit(f"the runs differ in {key}: {a[key]!r} and {b[key]!r}")
    for run in (a, b):
        if not str(run.get("device", "")).startswith("cpu") and not run.get("host_draws"):
            raise SystemExit(f"{run['device']} drew its starts on the GPU's generator: rerun with --host-draws")
    sa = [w is not None and w["end"] == "success" for w in a["worlds_detail"]]
    sb = [w is not None and w["end"] == "success" for w in b["worlds_detail"]]
    both = sum(x and y for x, y in zip(sa, sb))
    only_a = sum(x and not y for x, y in zip(sa, sb))
    only_b = sum(y and not x for x, y in zip(sa, sb))
    return {"task": a["task"], "worlds": a["worlds"], "seed": a["seed"], "a": a["device"], "b": b["device"],
            "successes_a": sum(sa), "successes_b": sum(sb), "both": both, "only_a": only_a, "only_b": only_b,
            "neither": len(sa) - both - only_a - only_b, "mcnemar_p": mcnemar_exact(only_a, only_b)}


def pool(results: list[dict]) -> dict:
    """The sums of several comparisons' counts, with McNemar's exact p over all their discordant worlds."""
    keys = ("worlds", "successes_a", "successes_b", "both", "only_a", "only_b", "neither")
    total = {k: sum(r[k] for r in results) for k in keys}
    return {"task": "+".join(r["task"] for r in results), "a": results[0]["a"], "b": results[0]["b"], **total,
            "mcnemar_p": mcnemar_exact(total["only_a"], total["only_b"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="pairs of fall_causes.py JSON files: A B [A2 B2 ...]")
    ap.add_argument("--json", default=None, help="write the comparisons (and the pooled one) here")
    args = ap.parse_args()
    if len(args.runs) % 2:
        raise SystemExit("give the runs in pairs: A B [A2 B2 ...]")
    results = []
    for path_a, path_b in zip(args.runs[::2], args.runs[1::2]):
        with open(path_a) as fa, open(path_b) as fb:
            results.append(compare(json.load(fa), json.load(fb)))
        print(json.dumps(results[-1]))
    pooled = pool(results) if len(results) > 1 else None
    if pooled:
        print(json.dumps({"pooled": pooled}))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"pairs": results, "pooled": pooled} if pooled else results[0], f, indent=1)


if __name__ == "__main__":
    main()
