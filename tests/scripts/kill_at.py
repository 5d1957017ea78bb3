"""Run ``scripts/train.py`` and SIGKILL it just before a chosen file-system operation (fault injection).

    python tests/scripts/kill_at.py SUBSTRING N [--trace FILE] -- <train.py overrides...>

Every ``os.replace``, ``os.rename``, ``os.unlink``/``os.remove`` and ``os.rmdir`` of the process is an
event, described as ``"<op> <path> [-> <dst>] [in <rmtree root>]"``; the process kills itself (SIGKILL, no
clean-up of any kind) just before the ``N``-th event whose description contains ``SUBSTRING``.
``N=0`` never kills; ``--trace`` writes every event's description, one per line.
"""

import os
import runpy
import shutil
import signal
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def main() -> None:
    argv = sys.argv[1:]
    sep = argv.index("--")
    opts, overrides = argv[:sep], argv[sep + 1:]
    substring, n = opts[0], int(opts[1])
    trace = open(opts[opts.index("--trace") + 1], "w") if "--trace" in opts else None
    seen = 0
    inside: list[str] = []

    def event(desc: str) -> None:
        nonlocal seen
        if inside:
            desc += f" in {inside[-1]}"
        if trace is not None:
            trace.write(desc + "\n")
            trace.flush()
        if n and substring in desc:
            seen += 1
            if seen == n:
                os.kill(os.getpid(), signal.SIGKILL)

    def wrap(name: str):
        real = getattr(os, name)

        def patched(*args, **kwargs):
            event(f"{name} {os.fspath(args[0])}" + (f" -> {os.fspath(args[1])}" if len(args) > 1 else ""))
            return real(*args, **kwargs)

        setattr(os, name, patched)

    for name in ("replace", "rename", "unlink", "remove", "rmdir"):
        wrap(name)
    real_rmtree = shutil.rmtree

    def rmtree(path, *args, **kwargs):
        inside.append(os.fspath(path))
        try:
            return real_rmtree(path, *args, **kwargs)
        finally:
            inside.pop()

    rmtree.avoids_symlink_attacks = real_rmtree.avoids_symlink_attacks
    shutil.rmtree = rmtree
    sys.argv = [str(ROOT / "scripts" / "train.py"), *overrides]
    sys.path.insert(0, str(ROOT / "scripts"))
    runpy.run_path(str(ROOT / "scripts" / "train.py"), run_name="__main__")


if __name__ == "__main__":
    main()
