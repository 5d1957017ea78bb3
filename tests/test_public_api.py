"""Every name the README and the package's docstrings show can be imported (issue 34, item 5).

* README: every ``from X import a, b`` / ``import X`` line (code blocks and inline code) and every dotted
  ``rpf_torchrl.…`` name in inline code;
* docstrings of every ``rpf_torchrl`` module, class, function and method: every Sphinx role target
  (``:class:`~rpf_torchrl.modules.EnsembleQNetwork```, ``:meth:`sample```, ...), resolved as Sphinx would
  (absolute, or relative to the documented class or module), and every dotted ``rpf_torchrl.…`` name in
  double backticks.

A name that resolves only through a deprecated alias (a ``DeprecationWarning``) counts as missing: the
README and docstrings must show where things live now. Moved names keep working for one release.
"""

from __future__ import annotations

import builtins
import importlib
import importlib.util
import inspect
import pkgutil
import re
import warnings
from pathlib import Path

import pytest

import rpf_torchrl

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
EXTERNAL = ("rpf_torchrl", "torchrl", "tensordict", "torch", "gymnasium", "numpy")

_ROLE = re.compile(r":(?:py:)?(class|func|meth|data|attr|mod|exc|obj):`([^`]+)`")
_FROM_IMPORT = re.compile(r"^[ \t]*from[ \t]+([\w.]+)[ \t]+import[ \t]+(\([^)]*\)|[^\n#;]+)", re.M)
_IMPORT = re.compile(r"^[ \t]*import[ \t]+([\w.]+)", re.M)
_DOTTED = re.compile(r"`{1,2}(rpf_torchrl(?:\.\w+)+)(?:\(\))?`{1,2}")


def _imported_names(mod: str, imported: str) -> list[str]:
    """``from mod import a, b as c, (d, e)`` -> ``["mod.a", "mod.b", "mod.d", "mod.e"]``."""
    out = []
    for item in imported.strip().strip("()").split(","):
        words = item.split()
        if words and re.fullmatch(r"\w+", words[0]):
            out.append(f"{mod}.{words[0]}")
    return out


def _is_absolute(target: str) -> bool:
    root = target.split(".")[0]
    if root in EXTERNAL or root in dir(builtins):
        return True
    return root not in ("rpf_torchrl",) and importlib.util.find_spec(root) is not None and "." in target


def _resolve(dotted: str):
    """The object named ``a.b.c`` (importing the longest module prefix), with deprecation warnings as errors."""
    parts = dotted.split(".")
    if len(parts) == 1 and hasattr(builtins, dotted):
        return getattr(builtins, dotted)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        for i in range(len(parts), 0, -1):
            try:
                obj = importlib.import_module(".".join(parts[:i]))
            except ImportError:
                continue
            for attr in parts[i:]:
                obj = getattr(obj, attr)
            return obj
    raise ImportError(dotted)


def _resolves(dotted: str) -> bool:
    try:
        _resolve(dotted)
        return True
    except (ImportError, AttributeError, DeprecationWarning):
        return False


def _package_modules() -> list:
    names = ["rpf_torchrl"] + [
        m.name for m in pkgutil.walk_packages(rpf_torchrl.__path__, "rpf_torchrl.") if not m.name.endswith("__main__")
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the deprecated modules themselves
        return [importlib.import_module(n) for n in names]


def _instance_attributes(module) -> set[str]:
    """``Class.attr`` for every ``self.attr = ...`` in a class of ``module`` (documented with ``:attr:``)."""
    out = set()
    for name, cls in vars(module).items():
        if inspect.isclass(cls) and cls.__module__ == module.__name__:
            try:
                source = inspect.getsource(cls)
            except (OSError, TypeError):
                continue
            out |= {f"{module.__name__}.{name}.{a}" for a in re.findall(r"self\.(\w+)\s*(?::[^=]+)?=", source)}
    return out


def _documented(module):
    """``(qualified context, docstring)`` of the module and everything defined in it."""
    yield module.__name__, module.__doc__ or ""
    for name, obj in vars(module).items():
        if getattr(obj, "__module__", None) != module.__name__:
            continue
        if inspect.isclass(obj):
            yield f"{module.__name__}.{name}", obj.__doc__ or ""
            for attr, member in vars(obj).items():
                func = member.fget if isinstance(member, property) else getattr(member, "__func__", member)
                if callable(func) or isinstance(member, property):
                    yield f"{module.__name__}.{name}", getattr(func, "__doc__", None) or ""
        elif inspect.isfunction(obj):
            yield module.__name__, obj.__doc__ or ""


def _role_target(text: str) -> str:
    m = re.search(r"<([^>]+)>", text)
    target = m.group(1) if m else text
    return target.lstrip("~!.").removesuffix("()")


def _docstring_names() -> list[tuple[str, str, str]]:
    """``(where, target, candidates)`` for every name shown in a docstring."""
    found = []
    for module in _package_modules():
        classes = [f"{module.__name__}.{n}" for n, c in vars(module).items()
                   if inspect.isclass(c) and c.__module__ == module.__name__]
        for context, doc in _documented(module):
            for role, text in _ROLE.findall(doc):
                target = _role_target(text)
                if role == "mod" or _is_absolute(target):
                    candidates = [target]
                else:  # relative: the documented class, its module (and the module's classes), the package
                    candidates = [f"{context}.{target}", f"{module.__name__}.{target}"]
                    candidates += [f"{c}.{target}" for c in classes]
                    candidates += [f"{pkg}.{target}" for pkg in ("rpf_torchrl", "rpf_torchrl.envs", "rpf_torchrl.modules",
                                                                 "rpf_torchrl.data", "rpf_torchrl.objectives")]
                found.append((context, text, candidates))
            for dotted in _DOTTED.findall(doc):
                found.append((context, dotted, [dotted]))
            code = "\n".join(line.strip()[4:] for line in doc.splitlines() if line.strip().startswith((">>> ", "... ")))
            for mod, imported in _FROM_IMPORT.findall(code):
                found += [(context, n, [n]) for n in _imported_names(mod, imported)]
    return found


def _resolves_any(candidates, attributes) -> bool:
    return any(c in attributes or _resolves(c) for c in candidates)


def _readme_names() -> list[str]:
    names = []
    blocks = re.findall(r"```python\n(.*?)```", README, re.S) + re.findall(r"`([^`\n]+)`", README)
    for code in blocks:
        for mod, imported in _FROM_IMPORT.findall(code):
            names += _imported_names(mod, imported)
        names += _IMPORT.findall(code)
    names += _DOTTED.findall(README)
    return sorted({n for n in names if n.split(".")[0] in EXTERNAL})


def test_the_scanners_find_names():
    assert len(_readme_names()) >= 5
    assert len(_docstring_names()) >= 100


def test_every_name_the_readme_shows_imports():
    missing = [n for n in _readme_names() if not _resolves(n)]
    assert not missing, f"README.md shows names that do not import: {missing}"


def test_every_name_the_docstrings_show_imports():
    attributes = set().union(*(_instance_attributes(m) for m in _package_modules()))
    missing = sorted({f"{where}: {text}" for where, text, candidates in _docstring_names()
                      if not _resolves_any(candidates, attributes)})
    assert not missing, "docstrings show names that do not import:\n" + "\n".join(missing)


# ------------------------------------------------------------------ old locations keep working, for one release
@pytest.mark.parametrize("statement", [
    "from rpf_torchrl.modules import SampleEnsembleMember",
    "from rpf_torchrl.modules.transforms import SampleEnsembleMember",
])
def test_moved_names_import_from_their_old_location_with_a_deprecation_warning(statement):
    import sys

    sys.modules.pop("rpf_torchrl.modules.transforms", None)
    namespace: dict = {}
    with pytest.warns(DeprecationWarning, match="from rpf_torchrl.envs import SampleEnsembleMember"):
        exec(statement, namespace)
    from rpf_torchrl.envs import SampleEnsembleMember

    assert namespace["SampleEnsembleMember"] is SampleEnsembleMember


def test_an_unknown_name_is_still_an_attribute_error():
    import rpf_torchrl.modules

    with pytest.raises(AttributeError, match="no attribute 'NoSuchThing'"):
        rpf_torchrl.modules.NoSuchThing


def test_make_thompson_actor_docstring_points_at_the_transform_where_it_lives():
    from rpf_torchrl.modules import make_thompson_actor

    doc = make_thompson_actor.__doc__
    assert "rpf_torchrl.envs.SampleEnsembleMember" in doc and "rpf_torchrl.modules.SampleEnsembleMember" not in doc
    assert "action_mask [*B, 6]" not in doc  # the env's mask is 7 wide; the actor reads its first A columns
