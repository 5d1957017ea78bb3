"""Benchmarks, each figure printed beside its peer measured in the same run, as a ratio.

    python scripts/bench.py env      # simulator vs highway-env intersection-v0
    python scripts/bench.py update   # K=10 batched update vs a loop of 10 networks vs K=1; sampling
    python scripts/bench.py train    # environment steps per second with updates, RPF vs DQN
    python scripts/bench.py sweep    # a population of 5 seeds vs 5 separate runs; the paper sweep's wall time
    python scripts/bench.py speed --baseline DIR   # a step part by part beside another checkout; floor; sweep
    python scripts/bench.py all
"""

import importlib
import sys

SUITES = ("env", "update", "train", "sweep", "speed")


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in SUITES + ("all",):
        raise SystemExit(f"usage: bench.py {{{','.join(SUITES)},all}} [options]; got {argv[:1]}")
    suites = SUITES if argv[0] == "all" else (argv[0],)
    for name in suites:
        print(f"== bench {name} ==", flush=True)
        importlib.import_module(f"rpf_torchrl.benchmarks.{name}").main(argv[1:])


if __name__ == "__main__":
    main()
