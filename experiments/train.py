"""Train OUTPACE on one env:  python -m experiments.train --env PointUMaze --seed 0

This file is the host side (the one place where Python meets jitted code): it builds the
`Program`, runs the schedule round by round through the jitted `Runner`, shows progress, writes
JSONL/CSV/TensorBoard logs and orbax checkpoints, and draws the plots at the end.
`--resume DIR` continues a run from its latest checkpoint (bit-identical on CPU) with the run's
saved `config.json`: flags may change only `checkpoint.SAFE_OVERRIDES` (budget, checkpoint and
eval cadence, run dir) and `--time-limit-s`; any other flag that differs is refused. The logs
go on from the checkpoint's env step (rows that a run which died after it had written are
dropped), and `wall_s` counts the earlier calls too.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Sequence

import jax
import numpy as np
import tyro
from tqdm import tqdm

from outpace_jax import checkpoint
from outpace_jax.config import TrainConfig, cpu_demo, resolve
from outpace_jax.trainer import Program, Runner, schedule


@dataclasses.dataclass(frozen=True)
class Args(TrainConfig):
    """OUTPACE training run (every TrainConfig field is a flag)."""

    demo: bool = False  # the short CPU demo of `make train` (small nets, 40k env steps)
    resume: str | None = None  # run directory to continue from its latest checkpoint
    time_limit_s: float | None = None  # stop early (checkpoint, eval, plots) after this long
    # > 0: compile every program before the first round, this many at a time
    # (`Runner.precompile`); 0: each when first called, overlapping the rounds already queued
    compile_threads: int = 0


def config_of(args: Args) -> TrainConfig:
    fields = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)}
    config = TrainConfig(**fields)
    return resolve(cpu_demo(config) if args.demo else config)


def parse(argv: Sequence[str] | None = None) -> tuple[Args, TrainConfig]:
    """Command line → (args, config). With `--resume DIR` the flags are parsed a second time
    with the run's saved config as their defaults, so a flag not given keeps the saved value
    (not the code's default) and `checkpoint.resume_config` refuses any unsafe change."""
    args = tyro.cli(Args, args=argv)
    if args.resume is None:
        return args, config_of(args)
    saved = checkpoint.load_config(args.resume)
    defaults = Args(**dataclasses.asdict(saved), resume=args.resume)
    args = tyro.cli(Args, args=argv, default=defaults)
    return args, checkpoint.resume_config(args.resume, config_of(args))


def default_run_dir(config: TrainConfig) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return os.path.join("runs", f"{config.env}-{config.preset}-s{config.seed}-{stamp}")


def _rewrite(path: str, lines: list[str]) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.writelines(lines)
    os.replace(tmp, path)  # a crash now leaves the old file or the new one, not half of one


def _truncate_logs(jsonl_path: str, csv_path: str, step: int) -> list[str] | None:
    """Keep the rows up to env step `step` that are not `final`, in both logs. Each
    `Logger.write` puts one line in each file, so CSV row i is JSONL line i; a line that a
    dying run cut short is dropped. Returns the CSV's column names (None: no CSV header yet),
    which the resumed run keeps writing in."""
    if not os.path.exists(jsonl_path):
        return None
    keep, lines = [], []
    with open(jsonl_path) as f:
        for n, line in enumerate(f, 1):
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                print(f"{jsonl_path}: line {n} is not JSON; dropped on resume")
                rec = None
            keep.append(rec is not None and rec["env_steps"] <= step and not rec.get("final"))
            if keep[-1]:
                lines.append(line.rstrip("\n") + "\n")
    _rewrite(jsonl_path, lines)
    if not os.path.exists(csv_path):
        return None
    with open(csv_path) as f:
        header, *rows = f.readlines() or [""]
    rows = [r.rstrip("\n") + "\n" for r, k in zip(rows, keep, strict=False) if k]
    _rewrite(csv_path, [header] + rows)
    return header.strip().split(",") if header.strip() else None


class Clock:
    """A run's wall-clock over all its calls (a resumed run starts from its checkpoint's
    `wall_s`) beside this call's own, which time limits are measured on."""

    def __init__(self):
        self.start, self.earlier_s = time.time(), 0.0

    def run_s(self) -> float:
        return self.earlier_s + time.time() - self.start

    def call_s(self) -> float:
        return time.time() - self.start


def scalars(metrics: dict) -> dict:
    return {k: float(np.asarray(v)) for k, v in metrics.items() if np.ndim(v) == 0}


class Logger:
    """JSONL (everything), CSV (scalars) and TensorBoard event files in the run directory.

    resume_step: continue the logs of a run resumed from its checkpoint at this many env steps.
    Rows past it (written after that checkpoint by a run that then died) and the end-of-run
    evaluation rows (`final`) are dropped first, so that the resumed run writes each env step
    once. TensorBoard's event files cannot be cut: the resumed writer marks the restart instead
    (`purge_step`), and TensorBoard hides the older events from there on."""

    def __init__(self, run_dir: str, resume_step: int | None = None):
        from tensorboardX import SummaryWriter

        resume = resume_step is not None
        jsonl_path = os.path.join(run_dir, "metrics.jsonl")
        self.csv_path = os.path.join(run_dir, "metrics.csv")
        self.csv_keys: list[str] | None = None
        if resume:
            self.csv_keys = _truncate_logs(jsonl_path, self.csv_path, resume_step)
        mode = "a" if resume else "w"
        self.jsonl = open(jsonl_path, mode)
        self.csv = open(self.csv_path, mode)
        # The event file's name holds the second it was opened in; the suffix keeps a resume
        # within that second from overwriting the earlier file.
        self.tb = SummaryWriter(os.path.join(run_dir, "tb"),
                                purge_step=resume_step + 1 if resume else None,
                                filename_suffix=f".from{resume_step}" if resume else "")

    def write(self, record: dict) -> None:
        self.jsonl.write(json.dumps(record) + "\n")
        self.jsonl.flush()
        flat = {k: v for k, v in record.items() if isinstance(v, int | float)}
        if self.csv_keys is None:
            self.csv_keys = sorted(flat)
            self.csv.write(",".join(self.csv_keys) + "\n")
        self.csv.write(",".join(str(flat.get(k, "")) for k in self.csv_keys) + "\n")
        self.csv.flush()
        for k, v in flat.items():
            if k != "env_steps":
                self.tb.add_scalar(k, v, record["env_steps"])

    def close(self) -> None:
        self.jsonl.close()
        self.csv.close()
        self.tb.close()


def compile_up_front(runner: Runner, state, config: TrainConfig, rounds: range, threads: int,
                     evaluate: bool, show: bool = False) -> tuple[int, float]:
    """`Runner.precompile` of the pieces these rounds call (and the standalone evaluation
    with `evaluate`), `threads` at a time: (programs, seconds); with `show` printed."""
    t0 = time.perf_counter()
    n = runner.precompile(state, [schedule(config, r) for r in rounds], evaluate=evaluate,
                          threads=threads)
    seconds = time.perf_counter() - t0
    if show:
        print(f"{n} programs compiled in {seconds:.0f} s", flush=True)
    return n, seconds


def train(config: TrainConfig | None, run_dir: str | None = None, resume: bool = False,
          progress: bool = True, time_limit_s: float | None = None,
          compile_threads: int = 0) -> dict:
    """Run `config` to its budget (or `time_limit_s` of wall-clock, whichever comes first);
    returns the final metrics. Writes everything to run_dir.

    resume: continue the run in `run_dir` with its saved config (`config` None: as saved; else
    it may differ only in `checkpoint.SAFE_OVERRIDES`, ValueError otherwise)."""
    if resume:
        if run_dir is None:
            raise ValueError("resume=True needs the run_dir to continue")
        config = checkpoint.resume_config(run_dir, config)
    elif config is None:
        raise ValueError("a new run needs a config")
    config = resolve(config)
    run_dir = run_dir or config.run_dir or default_run_dir(config)
    os.makedirs(run_dir, exist_ok=True)
    program = Program(config)
    runner = Runner(program)
    clock = Clock()
    state = runner.init(jax.random.PRNGKey(config.seed), program.default_hparams())
    start_round = 0
    eval_success: float | None = None
    if resume:
        state, meta = checkpoint.restore(run_dir, state, config=config)
        start_round = meta["round"]
        eval_success = meta.get("success")  # the progress bar's last eval (older: absent)
        clock.earlier_s = meta.get("wall_s", 0.0)
    else:
        checkpoint.save_config(run_dir, config)
    per_round = config.num_envs * program.T
    n_rounds = -(-config.total_env_steps // per_round)
    if compile_threads:  # every program the run calls (its final evaluation too), up front
        compile_up_front(runner, state, config, range(start_round, n_rounds), compile_threads,
                         evaluate=True, show=progress)
    log = Logger(run_dir, start_round * per_round if resume else None)
    bar = tqdm(total=n_rounds * per_round, initial=start_round * per_round, unit="step",
               disable=not progress, dynamic_ncols=True)
    last: dict = {}
    last_ckpt = start_round * per_round
    for r in range(start_round, n_rounds):
        state, metrics = runner.train_round(state, schedule(config, r))
        steps = (r + 1) * per_round
        record = {"round": r, "env_steps": steps, "wall_s": clock.run_s(),
                  **scalars(metrics), "goals": np.asarray(state.goals).round(3).tolist()}
        log.write(record)
        last = record
        eval_success = record.get("eval/success_rate", eval_success)
        bar.update(per_round)
        bar.set_postfix(success="—" if eval_success is None else f"{eval_success:.2f}",
                        curr=f"{record['train/curriculum_success']:.2f}",
                        sps=f"{steps / max(record['wall_s'], 1e-9):.0f}")
        out_of_time = time_limit_s is not None and clock.call_s() > time_limit_s
        if steps - last_ckpt >= config.checkpoint_every or r == n_rounds - 1 or out_of_time:
            checkpoint.save(run_dir, steps, state,
                            {"round": r + 1, "config": dataclasses.asdict(config),
                             "wall_s": clock.run_s(), "success": eval_success})
            last_ckpt = steps
        if out_of_time:
            break
    bar.close()
    final = {**last, **scalars(runner.evaluate(state)), "run_dir": run_dir}
    log.write({k: v for k, v in final.items() if k != "run_dir"} | {"final": True})
    log.close()
    from experiments import plot

    plot.draw_all(run_dir, program, state)
    return final


def main(argv: Sequence[str] | None = None) -> None:
    args, config = parse(argv)
    out = train(config, run_dir=args.resume or args.run_dir, resume=args.resume is not None,
                time_limit_s=args.time_limit_s, compile_threads=args.compile_threads)
    print(f"result: env={config.env} env_steps={out['env_steps']} "
          f"eval/success_rate={out['eval/success_rate']:.2f} wall_s={out['wall_s']:.0f} "
          f"(logs, checkpoints and plots in {out['run_dir']})")


if __name__ == "__main__":
    main()
