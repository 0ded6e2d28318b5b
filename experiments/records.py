"""Reading a run's metric log (`metrics.jsonl`): its records, its evaluations and the goals it
logged, and the slim curriculum history that `experiments.report` commits beside the CSVs. No
plotting here, so that a sweep's summaries need no matplotlib."""

from __future__ import annotations

import gzip
import json
import os

import numpy as np


def load_records(run_dir: str) -> list[dict]:
    return load_jsonl(os.path.join(run_dir, "metrics.jsonl"))


def evaluation_steps(rec: dict) -> int:
    """Env steps of the policy that a record's evaluation measured: eval/env_steps where
    logged (an evaluation inside a round's collect measures the policy the round started
    from), else the record's env steps (an evaluation after its round)."""
    return int(rec.get("eval/env_steps", rec["env_steps"]))


def evaluations(records: list[dict]) -> list[tuple[int, dict]]:
    """(env steps of the evaluated policy, record) of each evaluation in `load_records` order;
    the end-of-run evaluation (`final`) only where it measured a later policy than the last
    logged one (it repeats that one when the last round evaluated)."""
    out = []
    for rec in records:
        if "eval/success_rate" not in rec:
            continue
        step = evaluation_steps(rec)
        if rec.get("final") and out and step <= out[-1][0]:
            continue
        out.append((step, rec))
    return out


def logged_goals(records: list[dict]) -> list[tuple[int, np.ndarray]]:
    """(env steps, training goals [K, G]) of every round that logged its goals."""
    return [(r["env_steps"], np.asarray(r["goals"])) for r in records if "goals" in r]


# What OUTPACE's proposals log about what they chose from (`curriculum/*`, see the report's CSV).
CURRICULUM_DIAGNOSTICS = ("curriculum/goal_p", "curriculum/candidate_p_max",
                          "curriculum/candidate_p_min", "curriculum/goal_v",
                          "curriculum/candidate_v_max", "curriculum/goal_v_anchored",
                          "curriculum/candidate_v_anchored_max",
                          "curriculum/pool_to_final_min")
HISTORY_KEYS = ("goals", "eval/success_rate", *CURRICULUM_DIAGNOSTICS)
# gzip: the committed result folders hold one per member, ≈ 10× smaller so.
HISTORY_SUFFIX = ".history.jsonl.gz"


def history_records(records: list[dict], decimals: int = 3) -> list[dict]:
    """Of `load_records`' records, those holding any of `HISTORY_KEYS`, with env_steps and those
    keys only (goals rounded to `decimals`): each round's goals, evaluations and proposal
    diagnostics in ≈ 100 KB per 150 rounds of 20 goals (≈ 10 KB gzip-compressed), where
    metrics.jsonl takes ≈ 400 KB."""
    out = []
    for rec in records:
        kept = {k: rec[k] for k in HISTORY_KEYS if k in rec}
        if kept:
            if "goals" in kept:
                kept["goals"] = np.round(np.asarray(kept["goals"], np.float64), decimals).tolist()
            out.append({"env_steps": rec["env_steps"], **kept})
    return out


def load_jsonl(path: str) -> list[dict]:
    """The records of a JSON-lines file, gzip-compressed where its name ends in .gz."""
    with (gzip.open(path, "rt") if path.endswith(".gz") else open(path)) as f:
        return [json.loads(line) for line in f if line.strip()]


def write_jsonl_gz(path: str, records: list[dict]) -> None:
    """`records` as compact JSON lines, gzip-compressed with neither time stamp nor file name in
    the header, so that the same records give the same bytes."""
    with open(path, "wb") as raw, gzip.GzipFile("", "wb", fileobj=raw, mtime=0) as z:
        z.write("".join(json.dumps(r, separators=(",", ":")) + "\n" for r in records).encode())
