"""The README's promises: its first two commands, its Python example runs as written, and every relative link in
the docs names a file (and heading) a fresh clone has."""

import re
import shutil
import subprocess
from functools import lru_cache
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def test_first_two_commands_are_the_main_job_and_the_tests():
    first_block = re.search(r"```bash\n(.*?)```", README, re.S).group(1)
    commands = [line.split("#")[0].strip() for line in first_block.splitlines() if line.strip()]
    assert commands[:2] == ["make train", "make test"]


def test_python_example_runs():
    code = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    out = namespace["out"]
    assert out["action"].shape == (8,)
    assert {"cv", "action_cv", "fallback_used"} <= set(out.keys())


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")  # [text](target): the relative links the checker follows


def prose(md: Path) -> str:
    """``md``'s text without its fenced code blocks (where neither links nor headings count)."""
    return re.sub(r"```.*?```", "", md.read_text(), flags=re.S)


def relative_links(md: Path) -> list[tuple[str, Path, str]]:
    """``(target, linked file or folder, anchor)`` for every relative link in ``md``; a bare ``#anchor`` links
    ``md`` itself. Links with a scheme (https:, mailto:) are left out."""
    return [(t, (md.parent / path) if path else md, anchor) for t in LINK.findall(prose(md))
            if not re.match(r"[a-z]+:", t) for path, _, anchor in [t.partition("#")]]


@lru_cache(maxsize=None)
def anchors(md: Path) -> frozenset[str]:
    """The anchors a Markdown file offers: GitHub's heading slugs (lower case, punctuation dropped, spaces to
    hyphens, "-1", "-2" on repeats) outside code blocks, and explicit ``<a id="...">`` targets."""
    text = prose(md)
    found, seen = set(re.findall(r"<a (?:id|name)=\"([^\"]+)\"", text)), {}
    for heading in re.findall(r"^#+\s+(.*)$", text, flags=re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        found.add(slug if slug not in seen else f"{slug}-{seen[slug]}")
        seen[slug] = seen.get(slug, 0) + 1
    return frozenset(found)


def broken_links(md: Path) -> list[str]:
    """Every relative link in ``md`` (outside code blocks) whose file does not exist, or whose ``#anchor`` the
    Markdown file it names does not offer."""
    broken = []
    for target, linked, anchor in relative_links(md):
        if not linked.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and linked.suffix == ".md" and anchor not in anchors(linked.resolve()):
            broken.append(f"{target} (no such anchor)")
    return broken


def test_the_link_checker_finds_a_missing_file_and_a_missing_anchor(tmp_path):
    (tmp_path / "other.md").write_text("# A Heading, with `code`\n\n```\n# not a heading\n```\n<a id=\"here\"></a>\n")
    doc = tmp_path / "doc.md"
    doc.write_text("[ok](other.md#a-heading-with-code) [ok](other.md#here) [ok](https://example.org/x.md) "
                   "[gone](missing.md) [bad](other.md#not-a-heading) [self](#nowhere)\n")
    assert broken_links(doc) == ["missing.md (no such file)", "other.md#not-a-heading (no such anchor)",
                                 "#nowhere (no such anchor)"]


def git_ignored(paths: list[Path]) -> set[Path]:
    """Those of ``paths`` that git ignores (a fresh clone lacks them); none outside a git checkout."""
    if not (ROOT / ".git").exists() or shutil.which("git") is None:
        return set()
    out = subprocess.run(["git", "check-ignore", "--stdin"], cwd=ROOT, capture_output=True, text=True,
                         input="\n".join(str(p) for p in paths))
    return {Path(line).resolve() for line in out.stdout.splitlines()}


def docs() -> list[Path]:
    found = [p for p in ROOT.rglob("*.md") if not any(part.startswith(".") for part in p.relative_to(ROOT).parts)]
    ignored = git_ignored(found)
    return [p for p in found if p.resolve() not in ignored]


def test_every_relative_link_in_the_docs_resolves():
    files = docs()
    assert ROOT / "README.md" in files
    broken = {str(p.relative_to(ROOT)): b for p in files if (b := broken_links(p))}
    assert not broken, broken


def test_no_doc_links_to_a_file_a_fresh_clone_lacks():
    """A linked file that exists here but is git-ignored (a local output) would be a broken link on a clone."""
    linked = {md: [f.resolve() for _, f, _ in relative_links(md) if f != md] for md in docs()}
    ignored = git_ignored([f for files in linked.values() for f in files])
    lacking = {str(md.relative_to(ROOT)): gone for md, files in linked.items()
               if (gone := sorted(str(f.relative_to(ROOT)) for f in files if f in ignored))}
    assert not lacking, lacking
