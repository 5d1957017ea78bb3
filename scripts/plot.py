"""Make the paper's result figures (Fig. 5-8), and the value calibration over training, from a sweep folder of
``<agent>_seed<seed>`` runs.

    python scripts/plot.py outputs/paper_runs                   # figures into outputs/paper_runs/figures
    python scripts/plot.py outputs/x/multirun --out figs        # any depth; figures into figs/

Figures whose inputs are missing (e.g. no evaluation.json yet) are skipped with the reason.
"""

import argparse
import os
from pathlib import Path

from rpf_torchrl.checkpoint import RunFolderError
from rpf_torchrl.plotting import plot_all


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", help="folder holding <agent>_seed<seed>/metrics.csv (searched recursively)")
    p.add_argument("--out", default=None, help="output folder (default: SWEEP/figures)")
    p.add_argument("--min-step", type=int, default=None, help="leave out runs not yet at this step")
    args = p.parse_args(argv)
    out = Path(args.sweep) / "figures" if args.out is None else Path(args.out)
    if out.exists() and not out.is_dir():
        raise SystemExit(f"error: --out {out} is a file, not a folder (the figures are written into a folder)")
    existing = next(q for q in (out, *out.parents) if q.exists())
    if not os.access(existing, os.W_OK | os.X_OK):  # before the work, not after it
        raise SystemExit(f"error: cannot write in {existing} (read-only): use --out with a writable folder")
    try:
        paths = plot_all(args.sweep, out, min_step=args.min_step)
    except (FileNotFoundError, ValueError, RunFolderError) as e:
        raise SystemExit(f"error: {e}") from None
    for path in paths:
        print(path)
    return paths


if __name__ == "__main__":
    main()
