"""Reading a run's metric log (`metrics.jsonl`): its records, its evaluations and the goals it
logged. No plotting here, so that a sweep's summaries need no matplotlib."""

from __future__ import annotations

import json
import os

import numpy as np


def load_records(run_dir: str) -> list[dict]:
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]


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
