"""The isolation runs of issue 30 beside the claim-1 check, evaluation by evaluation.

Reads each run's per-seed ``metrics.csv`` (copied into ``<run>/rpf_seed<s>/`` here; the check's from
``../keras_check/``, the torch-init DQN's from the full re-run's run 1 ``../torch_rerun/run1/``) and writes ``table.md``: for every evaluation step, each run's range over its seeds of the
columns the check is judged on (issue 30 item 3), and, at each run's last evaluation, the check's criteria.
Run from this folder: ``python table.py``.
"""
import csv
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUNS = {  # name: (folder, what differs from the check)
    "check": (HERE.parent / "keras_check", "the check itself: keras init, beta = 1, timeouts = drop"),
    "prior0.7": (HERE / "prior0.7", "agent.prior_scale=0.7 (the prior as wide as the torch init's)"),
    "keras_rl": (HERE / "keras_rl", "training.timeouts=keras_rl (the authors' highway time-out transition)"),
    "torch_init": (HERE / "torch_init", "agent.network.init=torch (nn.Linear's init; the round-2 ablation's)"),
    "position@700k": (HERE / "position_fork700k", "agent.bootstrap_masks=position (the authors' bootstrap memory), "
                      "forked from the check at 700k (training.fork_from; the same run before)"),
    "terminal": (HERE / "terminal", "training.timeouts=terminal (the authors' later intersection code's time-outs)"),
    "f_joint128": (HERE / "f_joint128", "agent.network.joint_hidden=128 agent.network.prior_joint_hidden=64 (the "
                   "trainable network's joint layer twice as wide, the prior the paper's)"),
    "ens_target": (HERE / "ens_target", "agent.target_action=ensemble (each member's Double DQN target evaluates "
                   "the argmax of the ensemble's mean online Q at s'; not the paper's)"),
    "DQN (check)": (HERE.parent / "keras_check", "the check's Double DQN baseline (agent=dqn), for comparison"),
    "DQN (torch)": (HERE.parent / "torch_rerun" / "run1", "the full re-run's (run 1) Double DQN on the torch init "
                    "(agent=dqn agent.network.init=torch; seeds 0–2 of its population of seeds 0–4), for comparison"),
}
AGENT = {"DQN (check)": "dqn", "DQN (torch)": "dqn"}  # the runs that are not RPF
BASELINE = {"check": "DQN (check)", "torch_init": "DQN (torch)"}  # RPF run: the DQN on its init (the return bar)
SEEDS = (0, 1, 2)


def load(folder, agent="rpf", seeds=SEEDS):
    out = {}
    for s in seeds:
        m = folder / f"{agent}_seed{s}" / "metrics.csv"
        if m.exists():
            with open(m) as f:
                out[s] = {int(r["step"]): {k: float(v) for k, v in r.items() if k != "step"} for r in csv.DictReader(f)}
    return out


def rng(vals, fmt="{:.2f}"):
    lo, hi = min(vals), max(vals)
    return fmt.format(lo) if fmt.format(lo) == fmt.format(hi) else f"{fmt.format(lo)}…{fmt.format(hi)}"


def cell(per_seed, step):
    rows = [per_seed[s][step] for s in per_seed if step in per_seed[s]]
    if len(rows) < len(per_seed):  # only steps that every seed has
        return "—"
    to = rng([r["eval/timeout_rate"] for r in rows])
    over = rng([r["eval/q0_mean"] - r["eval/return0_mean"] for r in rows], "{:+.2f}")
    above = rng([100 * r["eval/share_q_above_1"] for r in rows], "{:.0f}")
    ret = sum(r["eval/return"] for r in rows) / len(rows)
    return f"{to} / {over} / {above}% / {ret:.2f}"


def verdict(per_seed):
    last = min(1_000_000, min(max(v) for v in per_seed.values()))  # the check is judged at 1M
    late = {s: [per_seed[s][k]["eval/timeout_rate"] for k in per_seed[s] if 500_000 <= k <= last] for s in per_seed}
    ok_to = all(max(v) <= 0.05 and sum(v) / len(v) <= 0.02 for v in late.values() if v)
    ok_above = all(per_seed[s][last]["eval/share_q_above_1"] <= 0.10 for s in per_seed)
    ok_q0 = all(abs(per_seed[s][last]["eval/q0_mean"] - per_seed[s][last]["eval/return0_mean"]) <= 0.15 for s in per_seed)
    yn = lambda b: "yes" if b else "**no**"
    return last, yn(ok_to), yn(ok_above), yn(ok_q0)


def main():
    data = {name: load(folder, AGENT.get(name, "rpf")) for name, (folder, _) in RUNS.items()}
    data = {k: v for k, v in data.items() if len(v) == len(SEEDS)}
    steps = sorted({k for v in data.values() for s in v.values() for k in s if 200_000 <= k <= 1_000_000})  # the check's span
    lines = ["Each cell: time-outs / Q at the first decision minus the return from it / share of decisions with Q > 1 "
             "/ mean test return, as ranges over seeds 0–2 (100 test episodes each, greedy, no criterion).", "",
             "| step | " + " | ".join(data) + " |", "|---" * (len(data) + 1) + "|"]
    for step in steps:
        lines.append(f"| {step // 1000}k | " + " | ".join(cell(data[n], step) for n in data) + " |")
    lines += ["", "The check's criteria (issue 30 item 3) at each run's last evaluation so far, from 500k: time-outs ≤ 0.05 at "
              "every evaluation and ≤ 0.02 on average; Q > 1 in ≤ 10% of decisions; |Q at the first decision − return| "
              "≤ 0.15 (the last two are judged at 1M).", "",
              "| run | differs from the check by | last step | time-outs | Q > 1 ≤ 10% | Q within 0.15 |", "|---|---|---|---|---|---|"]
    for n in data:
        last, a, b, c = verdict(data[n])
        judged = last >= 1_000_000  # the share and the first-decision bars are judged at 1M
        lines.append(f"| {n} | {RUNS[n][1]} | {last // 1000}k | {a if last >= 500_000 else '—'} | "
                     f"{b if judged else '—'} | {c if judged else '—'} |")
    lines += ["", "The last bar: RPF's mean test return over seeds 0–2 at 1M ≥ that of DQN on the same init.", "",
              "| run | RPF return at 1M | DQN | its return at 1M | RPF ≥ DQN |", "|---|---|---|---|---|"]
    for n, base in BASELINE.items():
        ret = {k: [data[k][s][1_000_000]["eval/return"] for s in data[k] if 1_000_000 in data[k][s]]
               for k in (n, base) if k in data}
        if len(ret.get(n, [])) < len(SEEDS):
            continue
        rpf = sum(ret[n]) / len(ret[n])
        if len(ret.get(base, [])) < len(SEEDS):
            lines.append(f"| {n} | {rpf:.3f} | {base} | not there yet | — |")
            continue
        dqn = sum(ret[base]) / len(ret[base])
        lines.append(f"| {n} | {rpf:.3f} | {base} | {dqn:.3f} | {'yes' if rpf >= dqn else '**no**'} |")
    (HERE / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
