"""The full re-run on the torch init (issue 30 item 4) as it goes, evaluation by evaluation.

Reads each seed's ``metrics.csv`` (copied into ``<agent>_seed<s>/`` here) and writes ``table.md``: for every
evaluation step, RPF's and DQN's ranges over the seeds evaluated at that step of the columns the re-run is judged
on, with the count of seeds, and at each method's last step the item's bars (judged at 3M). The cells are those of
``../isolation/table.py``. Run from this folder: ``python table.py`` (this run, run 3), ``python table.py run1`` (run 1,
lost at 2.1M), ``python table.py run2`` (run 2, lost at RPF 1.8M after DQN's 3M).
"""
import importlib.util
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("isolation_table", HERE.parent / "isolation" / "table.py")
iso = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(iso)
SEEDS = (0, 1, 2, 3, 4)


def cell(per_seed, step):
    have = {s: v for s, v in per_seed.items() if step in v}
    if not have:
        return "—"
    return f"{iso.cell(have, step)} ({len(have)})"


def same_as(root: Path, other: Path, agent: str) -> str:
    """How far ``root``'s runs of ``agent`` repeat ``other``'s, over the evaluations both have: run 3 trains as run 2
    did (the same commit, config and seeds), so up to where run 2 was lost its numbers should be run 2's."""
    mine, theirs = iso.load(root, agent, SEEDS), iso.load(other, agent, SEEDS)
    n, differ, most, shared = 0, {}, 0.0, 0
    for s in mine:
        for step in sorted(set(mine[s]) & set(theirs.get(s, {}))):
            n, shared = n + 1, max(shared, step)
            for k, v in mine[s][step].items():
                if v != theirs[s][step][k]:
                    differ[k] = differ.get(k, 0) + 1
                    most = max(most, abs(v - theirs[s][step][k]))
    what = ("every column equal" if not differ else
            "; ".join(f"{k} differs in {c}" for k, c in sorted(differ.items())) + f" (by at most {most:.2g})")
    return (f"{agent.upper()} against {other.name}/, over the {n} evaluations both have (to {shared // 1000}k): "
            f"{what}.")


def main(root: Path = HERE):
    # run 3 trains RPF first, on both cores; until its own DQN runs, DQN's column is run 2's (the same commit and
    # config, evaluated on the same test episodes), and the table says so
    dqn_root = root if any(root.glob("dqn_seed*/metrics.csv")) or root != HERE else HERE / "run2"
    data = {"RPF": iso.load(root, "rpf", SEEDS), "DQN": iso.load(dqn_root, "dqn", SEEDS)}
    # while run 3's own DQN is short of 3M, run 2's DQN stands beside it (the comparison until then)
    run2_dqn = (iso.load(HERE / "run2", "dqn", SEEDS) if dqn_root == root == HERE and not all(
        3_000_000 in data["DQN"].get(s, {}) for s in SEEDS) else None)
    shown = dict(data, **({"DQN (run 2)": run2_dqn} if run2_dqn else {}))
    cols = list(shown)
    steps = sorted({k for v in shown.values() for s in v.values() for k in s})
    lines = ["Each cell: time-outs / Q at the first decision minus the return from it / share of decisions with Q > 1 "
             "/ mean test return, as ranges over the seeds evaluated at that step (their number in brackets; 100 test "
             "episodes each, greedy, no criterion).", "",
             "| step | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    if root == HERE:  # run 3: how far it repeats run 2, and where DQN's column comes from
        lines[1:1] = ["", same_as(root, HERE / "run2", "rpf")] + (
            ["", same_as(root, HERE / "run2", "dqn")] if dqn_root == root else
            ["", f"DQN: run 2's five seeds ({dqn_root.name}/, the same commit and config)."])
    lines += ["| " + " | ".join([f"{step // 1000}k"] + [cell(shown[c], step) for c in cols]) + " |" for step in steps]
    done = all(3_000_000 in d.get(s, {}) for d in data.values() for s in SEEDS)
    lines += ["", "Item 4's bars at 3M: every RPF seed with Q > 1 in ≤ 5% of decisions and Q at the first decision "
              "within 0.1 of the return; RPF's mean return above DQN's.", ""]
    if not done:
        lines.append("Not all ten runs are at 3M yet.")
    else:
        at = {n: [d[s][3_000_000] for s in SEEDS] for n, d in data.items()}
        above = max(r["eval/share_q_above_1"] for r in at["RPF"])
        gap = max(abs(r["eval/q0_mean"] - r["eval/return0_mean"]) for r in at["RPF"])
        ret = {n: sum(r["eval/return"] for r in v) / len(v) for n, v in at.items()}
        yn = lambda b: "yes" if b else "**no**"
        lines += ["| bar | RPF at 3M | met |", "|---|---|---|",
                  f"| Q > 1 ≤ 5% (worst seed) | {100 * above:.1f}% | {yn(above <= 0.05)} |",
                  f"| abs(Q0 − return) ≤ 0.1 (worst seed) | {gap:.3f} | {yn(gap <= 0.1)} |",
                  f"| mean return > DQN's | {ret['RPF']:.3f} vs {ret['DQN']:.3f} | {yn(ret['RPF'] > ret['DQN'])} |"]
        # each evaluation is 100 episodes, and the share of Q > 1 moves from one to the next: beside the 3M figure,
        # each seed's mean over the eleven evaluations from 2.5M to 3M
        late = [k for k in range(2_500_000, 3_000_001, 50_000)]
        lines += ["", "Per seed at 3M, and in brackets the mean over the evaluations from 2.5M to 3M:", "",
                  "| seed | RPF: Q > 1 | RPF: Q0 − return | RPF: return | DQN: return |", "|---|---|---|---|---|"]
        for s in SEEDS:
            def both(per_seed, value, fmt):  # value: an evaluation's row -> a number
                late_mean = sum(value(per_seed[s][k]) for k in late if k in per_seed[s]) / sum(
                    k in per_seed[s] for k in late)
                return f"{fmt(value(per_seed[s][3_000_000]))} ({fmt(late_mean)})"
            rpf, dqn = data["RPF"], data["DQN"]
            lines.append(" | ".join([
                f"| {s}", both(rpf, lambda r: r["eval/share_q_above_1"], lambda v: f"{100 * v:.1f}%"),
                both(rpf, lambda r: r["eval/q0_mean"] - r["eval/return0_mean"], lambda v: f"{v:+.3f}"),
                both(rpf, lambda r: r["eval/return"], lambda v: f"{v:.3f}"),
                both(dqn, lambda r: r["eval/return"], lambda v: f"{v:.3f}")]) + " |")
    (root / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(HERE / sys.argv[1] if len(sys.argv) > 1 else HERE)
