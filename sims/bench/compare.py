"""``odeplan bench compare``: two ``bench robust`` runs on the same seeds, family by family.

Two policies run on the same seeds meet the same disturbances, so their outcomes pair up
seed by seed. The difference of success rates is then judged against the spread of the
per-seed differences d_i = a_i − b_i (each −1, 0 or +1), not against two independent
binomial errors: its standard error is std(d, ddof=1) / √n. Seeds where only one of the
two succeeded are listed, since they are where to look.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from sims.exceptions import SimConfigError

SAME = ("task", "seed", "episodes", "scale")


def load_run(path: str | Path) -> dict[str, Any]:
    """A ``bench robust`` JSON, with a clear error for a missing or foreign file."""
    p = Path(path)
    try:
        run = json.loads(p.read_text())
    except FileNotFoundError as err:
        raise SimConfigError(f"bench compare: no file {str(p)!r}") from err
    except json.JSONDecodeError as err:
        raise SimConfigError(f"bench compare: {str(p)!r} is not JSON ({err})") from err
    if not isinstance(run, dict) or "nominal" not in run or "disturbances" not in run:
        raise SimConfigError(f"bench compare: {str(p)!r} is not a `bench robust` JSON "
                             "(no 'nominal' and 'disturbances')")  # fmt: skip
    return run


def outcomes(row: dict[str, Any], seeds: range, where: str) -> list[int]:
    """1 for each seed that succeeded, 0 for each that failed, from a family's ``failed_seeds``."""
    if "failed_seeds" not in row:
        raise SimConfigError(f"bench compare: {where} has no per-seed outcomes ('failed_seeds'): rerun it with "
                             "this version of `bench robust`")  # fmt: skip
    failed = set(row["failed_seeds"])
    return [0 if s in failed else 1 for s in seeds]


def paired(a: list[int], b: list[int], seeds: range) -> dict[str, Any]:
    """a − b in success rate with the paired standard error, and the seeds where they differ."""
    n = len(a)
    d = [x - y for x, y in zip(a, b, strict=True)]
    mean = sum(d) / n
    se = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1) / n) if n > 1 else None
    return {"a": sum(a) / n, "b": sum(b) / n, "difference": mean, "standard_error": se,
            "only_a": [s for s, x in zip(seeds, d, strict=True) if x > 0],
            "only_b": [s for s, x in zip(seeds, d, strict=True) if x < 0]}  # fmt: skip


def families(run: dict[str, Any]) -> dict[str, Any]:
    """The nominal row and every applicable disturbance's row of one run, by name."""
    return {"nominal": run["nominal"], **{k: v for k, v in run["disturbances"].items() if v.get("applicable", True)}}


def compare_runs(a_path: str | Path, b_path: str | Path) -> dict[str, Any]:
    """Per family (the nominal run first), A's and B's success, A − B and its paired standard
    error, and the seeds only one of them succeeded on. Both runs must share the task, the
    seeds and the scale of the disturbances; families only one of them ran are listed apart.
    Their latencies may differ (a measured run against a fixed one): both are given."""
    a, b = load_run(a_path), load_run(b_path)
    differ = {k: (a.get(k), b.get(k)) for k in SAME if a.get(k) != b.get(k)}
    if differ:
        said = ", ".join(f"{k} {x!r} against {y!r}" for k, (x, y) in differ.items())
        raise SimConfigError(f"bench compare: the two runs are not on the same seeds and magnitudes ({said})")
    seeds = range(int(a["seed"]), int(a["seed"]) + int(a["episodes"]))
    rows_a, rows_b = families(a), families(b)
    compared: dict[str, Any] = {}
    for name in [n for n in rows_a if n in rows_b]:
        p = paired(outcomes(rows_a[name], seeds, f"{a_path} ({name})"),
                   outcomes(rows_b[name], seeds, f"{b_path} ({name})"), seeds)  # fmt: skip
        p["limit_violations"] = [rows_a[name].get("limit_violations"), rows_b[name].get("limit_violations")]
        compared[name] = p
    return {
        "a": {"path": str(a_path), "policy": a.get("policy"), "mode": a.get("mode"), "checkpoint": a.get("checkpoint")},
        "b": {"path": str(b_path), "policy": b.get("policy"), "mode": b.get("mode"), "checkpoint": b.get("checkpoint")},
        "task": a["task"], "seed": a["seed"], "episodes": a["episodes"], "scale": a["scale"], "families": compared,
        "only_in_a": sorted(set(rows_a) - set(rows_b)), "only_in_b": sorted(set(rows_b) - set(rows_a)),
        "latency": [a.get("latency"), b.get("latency")],
    }  # fmt: skip
