"""Item 4's share of decisions with Q > 1, split, on every kept RPF agent from 2.1M on (not only at 3M).

One evaluation's share moves a lot from one kept agent to the next (100 test episodes each, the agent 100k steps
apart), so the bar's 3M figure is one draw. For each kept step (``snapshots/<step>/agent.pt``) of each RPF seed under
the given run folders: the share of decisions with the ensemble's mean Q of the played action above 1, split into
the goal's own decision (the one whose step reaches the goal: its target is exactly 1), the one before it and the
rest; the share above 1.02; Q at the first decision minus the return from it. Then each seed's mean over its kept
agents. The per-agent figures are ``rpf_torchrl.analysis.value_calibration``'s (``reproduce.py calibration``), cached
as ``<out>/<step>.json`` (one list of that stage's rows per step).

    python outputs/paper_sweep/torch_rerun/kept_split.py --out DIR RUN_FOLDER... [--from 2100000]
"""
import argparse
import json
from pathlib import Path

import torch

from rpf_torchrl.analysis import agent_files, value_calibration


def rows_at(step: int, runs: list[Path], out: Path) -> list[dict]:
    cache = out / f"{step}.json"
    agents = {r: list(r.glob(f"rpf_seed*/snapshots/{step}/agent.pt")) for r in runs}
    have = [r for r, found in agents.items() if found]
    if not have:
        return []
    if cache.is_file():
        rows = json.loads(cache.read_text())
        if len(rows) == sum(map(len, agents.values())):
            return rows
    rows = value_calibration(agent_files(have, agent="rpf", milestone=step))
    cache.write_text(json.dumps(rows, indent=1) + "\n")
    return rows


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--from", dest="start", type=int, default=2_100_000)
    a = p.parse_args()
    torch.set_num_threads(1)
    a.out.mkdir(parents=True, exist_ok=True)
    steps = sorted({int(s.name) for r in a.runs for s in r.glob("rpf_seed*/snapshots/*") if s.name.isdigit()})
    per_seed: dict[str, list[tuple]] = {}
    for step in (s for s in steps if s >= a.start):
        for row in rows_at(step, a.runs, a.out):
            where, above = row["excess"]["above_1_where"], row["excess"]["above"]
            per_seed.setdefault(row["agent"].split("@")[0], []).append((
                step, row["share_q_above_1"], where["goal_last"], where["goal_before_last"], where["other"],
                above["1.02"], row["q0_mean"] - row["return0_mean"]))
    cols = ("Q > 1", "goal's own", "one before", "the rest", "Q > 1.02", "Q0 − return")
    print("| seed | step | " + " | ".join(cols) + " |\n|---|---|" + "---|" * len(cols))
    for seed, rows in sorted(per_seed.items()):
        for r in rows:
            print(f"| {seed} | {r[0] / 1e6:.1f}M | " + " | ".join(f"{100 * v:.1f}%" for v in r[1:6]) + f" | {r[6]:+.3f} |")
        n = len(rows)
        mean = [sum(r[i] for r in rows) / n for i in range(1, 7)]
        lo, hi = min(r[1] for r in rows), max(r[1] for r in rows)
        print(f"| {seed} | **mean of {n}** ({rows[0][0] / 1e6:.1f}–{rows[-1][0] / 1e6:.1f}M; Q > 1 "
              f"{100 * lo:.1f}–{100 * hi:.1f}%) | " + " | ".join(f"**{100 * v:.1f}%**" for v in mean[:5])
              + f" | **{mean[5]:+.3f}** |")


if __name__ == "__main__":
    main()
