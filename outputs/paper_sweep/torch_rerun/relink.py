"""Mend the relative links of Markdown files after a folder moved (finalize: outputs/paper -> xavier_normal_3M).

    python relink.py OLD NEW [--stayed NAME ...]   # run from the repository root, after `git mv OLD NEW`

Every relative link in NEW's Markdown files (outside code blocks) is rewritten to reach the same file as before:
a target inside OLD now lies inside NEW, unless it is one of the --stayed names (files moved back into OLD, such
as benchmarks.md). Prints each change. The other files' links into OLD are left to a decision by hand (the
README's links to outputs/paper: the new folder or the old one); the link checker names each of them:
`python -m pytest tests/test_readme.py -k resolves`.
"""
from __future__ import annotations

import argparse
import os
import re
from pathlib import Path

LINK = re.compile(r"\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```.*?^```", re.M | re.S)


def _moved(target: Path, old: Path, new: Path, stayed: set[str]) -> Path:
    """Where the file that was at ``target`` (absolute, normalised) lies now."""
    try:
        rest = target.relative_to(old)
    except ValueError:
        return target
    return target if str(rest) in stayed else new / rest


def relink_file(md: Path, old_dir: Path, old: Path, new: Path, stayed: set[str]) -> list[tuple[str, str]]:
    """Rewrite ``md``'s links, which were written from ``old_dir``; returns (before, after) per change."""
    text = md.read_text()
    fenced = [m.span() for m in FENCE.finditer(text)]
    changes = []

    def fix(m: re.Match) -> str:
        if any(a <= m.start() < b for a, b in fenced):
            return m.group(0)
        link = m.group(1)
        path, hash_, anchor = link.partition("#")
        if not path or re.match(r"[a-z]+:", link):
            return m.group(0)
        was = Path(os.path.normpath(old_dir / path))
        now = _moved(was, old, new, stayed)
        rel = os.path.relpath(now, md.parent)
        if path.endswith("/") and not rel.endswith("/"):
            rel += "/"
        out = rel + hash_ + anchor
        if out == link:
            return m.group(0)
        changes.append((link, out))
        return f"]({out})"

    text = LINK.sub(fix, text)
    if changes:
        md.write_text(text)
    return changes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--stayed", nargs="*", default=[], help="names inside OLD that are in OLD again")
    ap.add_argument("--root", default=".")
    args = ap.parse_args()
    root = Path(args.root).resolve()
    old, new = (root / args.old).resolve(), (root / args.new).resolve()
    if old.exists() and any(p.suffix == ".md" and p.name not in args.stayed for p in old.rglob("*")):
        raise SystemExit(f"{old} still holds Markdown files: git mv it to {new} first")
    if not new.is_dir():
        raise SystemExit(f"no folder {new}")
    stayed = set(args.stayed)
    for md in sorted(new.rglob("*.md")):
        old_dir = old / md.parent.relative_to(new)
        for a, b in relink_file(md, old_dir, old, new, stayed):
            print(f"{md.relative_to(root)}: {a} -> {b}")


if __name__ == "__main__":
    main()
