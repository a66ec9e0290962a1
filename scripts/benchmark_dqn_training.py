"""Time the training of one group's DQN agent, then evaluate it against the baselines.

    python scripts/benchmark_dqn_training.py --group group1 [--threads 1] [--out DIR] [overrides ...]

Runs the stages of ``+experiment=dqn_<group>`` (same settings as the shipped agent) in
``--out`` (default: a temporary folder), without touching the shipped checkpoint, and
prints the training wall time, the env frames per second and ⟨r⟩ (mean ± std over the
evaluation trials) of the agent and of the baselines. Exit status 1 if the agent does not
beat the ``fixed`` and ``kuramoto`` baselines or training took more than ``--budget-s``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from hydra import compose, initialize_config_dir

import phase_rl.config  # noqa: F401
from phase_rl.train import CONF_DIR, run_stages


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--group", default="group1", choices=["group1", "group2"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--budget-s", type=float, default=600.0)
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides, e.g. trainer.dqn.total_frames=1000000")
    args = parser.parse_args()

    overrides = [f"+experiment=dqn_{args.group}", "trainer.dqn.checkpoint=null", "progress=false",
                 f"threads={args.threads}", *args.overrides]
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    out = args.out or Path(tempfile.mkdtemp(prefix=f"bench_dqn_{args.group}_"))
    start = time.perf_counter()
    run = run_stages(cfg, out)
    total = time.perf_counter() - start

    train = run.results["dqn"][args.group]
    group = run.results["groups"][args.group]
    print(f"group: {args.group}   threads: {args.threads}   run dir: {out}")
    print(f"training: {train['frames']} frames ({train['decisions']} decisions, {train['updates']} updates) "
          f"in {train['train_seconds']:.1f} s = {train['frames'] / train['train_seconds']:.0f} frames/s; "
          f"train + eval {total:.1f} s")
    rows = [("dqn", group["dqn"])] + list(group["baselines"].items())
    for name, entry in rows:
        print(f"  {name:14s} <r> = {entry['r_mean']:.4f} ± {entry['r_std']:.4f}")
    beats = all(group["dqn"]["r_mean"] > group["baselines"][b]["r_mean"] for b in ("fixed", "kuramoto")
                if b in group["baselines"])
    in_budget = train["train_seconds"] <= args.budget_s
    summary = {"group": args.group, "train_seconds": train["train_seconds"], "frames": train["frames"],
               "beats_fixed_and_kuramoto": beats, "within_budget": in_budget}
    print(json.dumps(summary))
    return 0 if beats and in_budget else 1


if __name__ == "__main__":
    sys.exit(main())
