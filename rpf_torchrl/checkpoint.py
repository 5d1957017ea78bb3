"""Run-folder mechanics that must survive a kill at any instant and never run code from a file.

* :class:`CheckpointStore` — versioned checkpoint folders ``checkpoint/step_<step>/`` and an atomically
  replaced pointer ``checkpoint/LATEST``. A version is built aside (``.tmp-…``), sealed with a
  ``MANIFEST.json`` (size and SHA-256 of every file), then renamed into place, then the pointer is
  replaced: a ``step_*`` folder is complete or absent at every instant. Old versions are renamed to
  ``.trash-…`` before they are deleted, so a kill during a deletion leaves only trash (removed at the
  next save). :meth:`CheckpointStore.load` validates the pointed-to version against its manifest
  (a truncated, zeroed or extra file is refused) and falls back, with a warning, to the newest
  other valid version.
* :func:`save_state` / :func:`load_state` — a nested state (dicts, lists, tuples, numbers, strings,
  tensors, TensorDicts, NumPy arrays) as ``state.json`` plus ``tensors.pt``; the tensors load with
  ``torch.load(weights_only=True)``, everything else is JSON. Nothing is unpickled.
* :class:`RunLock` — one run per folder: an ``fcntl`` lock on ``<run>/.lock``, held while training;
  a second run refuses at once, and a lock of a dead process is free (the OS drops it).
* :func:`check_resume_config` — the whole config of a resumed run must equal the checkpoint's,
  except the keys in :data:`RESUMABLE_KEYS`; the first other difference is refused, naming the key.
* :func:`restore_csv_scalars` — rewrite the CSV logger's per-metric files from the checkpointed rows
  (no duplicated rows after a kill and resume).

Trust model: a run folder written by this code is data. ``state.json`` is parsed as JSON, tensors
load with ``weights_only=True``, the replay memmaps are raw arrays with JSON metadata; a ``.pkl`` or
``.pickle`` file in a checkpoint is refused, never read.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import math
import os
import shutil
import uuid
import warnings
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

MANIFEST = "MANIFEST.json"
POINTER = "LATEST"
PREFIX = "step_"
FORMAT = 1

#: Config keys that may differ between a checkpoint and the run that resumes it: how far to train,
#: whether to resume, and how progress is shown and logged. Every other key must match.
RESUMABLE_KEYS = frozenset({
    "training.total_steps",
    "training.stop_after_steps",
    "training.checkpoint_interval",  # when checkpoints are written changes no number (tests/test_train.py)
    "training.snapshot_steps",  # which agent files are kept changes no number (tests/test_snapshots.py)
    "training.resume",
    "logger.progress_bar",
    "logger.log_interval",
    "experiment_name",
})


class CheckpointError(RuntimeError):
    """A checkpoint folder that is missing, incomplete or corrupt (the message names the file)."""


class ResumeError(ValueError):
    """A checkpoint that this config may not continue (the message names the key)."""


class RunFolderBusy(RuntimeError):
    """Another live process holds the run folder's lock."""



# ---------------------------------------------------------------------------------------- state files
def _encode(obj: Any, tensors: dict[str, torch.Tensor], where: str) -> Any:
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, np.bool_):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        obj = float(obj)
        return obj if math.isfinite(obj) else {"__float__": repr(obj)}
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, torch.Tensor):
        key = str(len(tensors))
        tensors[key] = obj.detach()
        return {"__tensor__": key}
    if isinstance(obj, TensorDictBase):
        return {"__tensordict__": _encode(obj.to_dict(), tensors, where), "batch_size": list(obj.batch_size)}
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tolist(), "dtype": str(obj.dtype)}
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(v, tensors, f"{where}[{i}]") for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode(v, tensors, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        plain = all(isinstance(k, str) and not k.startswith("__") for k in obj)  # else it could read as a tag
        if plain:
            return {k: _encode(v, tensors, f"{where}/{k}") for k, v in obj.items()}
        return {"__items__": [[_encode(k, tensors, where), _encode(v, tensors, f"{where}/{k}")]
                              for k, v in obj.items()]}
    raise TypeError(f"cannot store a {type(obj).__name__} at {where or '/'} in a checkpoint (tensors and JSON only)")


def _decode(tree: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(tree, list):
        return [_decode(v, tensors) for v in tree]
    if not isinstance(tree, dict):
        return tree
    if len(tree) == 1:
        (tag, value), = tree.items()
        if tag == "__float__":
            return float(value)
        if tag == "__tensor__":
            return tensors[value]
        if tag == "__tuple__":
            return tuple(_decode(v, tensors) for v in value)
        if tag == "__items__":
            return {_decode(k, tensors): _decode(v, tensors) for k, v in value}
    if set(tree) == {"__tensordict__", "batch_size"}:
        return TensorDict(_decode(tree["__tensordict__"], tensors), batch_size=tree["batch_size"])
    if set(tree) == {"__ndarray__", "dtype"}:
        return np.asarray(tree["__ndarray__"], dtype=np.dtype(tree["dtype"]))
    return {k: _decode(v, tensors) for k, v in tree.items()}


def save_state(state: dict[str, Any], folder: str | os.PathLike) -> None:
    """Write ``state`` as ``folder/state.json`` (everything but tensors) and ``folder/tensors.pt``."""
    folder = Path(folder)
    tensors: dict[str, torch.Tensor] = {}
    tree = _encode(state, tensors, "")
    torch.save(tensors, folder / "tensors.pt")
    (folder / "state.json").write_text(json.dumps({"format": FORMAT, "state": tree}))


def load_state(folder: str | os.PathLike) -> dict[str, Any]:
    """Read what :func:`save_state` wrote (JSON and ``weights_only=True`` tensors; no pickle)."""
    folder = Path(folder)
    try:
        doc = json.loads((folder / "state.json").read_text())
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ValueError(f"unknown format {doc.get('format') if isinstance(doc, dict) else doc!r}")
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{folder / 'state.json'} is not a checkpoint state: {e}") from None
    try:
        tensors = torch.load(folder / "tensors.pt", map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to read is a corrupt file
        raise CheckpointError(f"{folder / 'tensors.pt'} is not a tensor file: {type(e).__name__}: {e}") from None
    try:
        return _decode(doc["state"], tensors)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{folder / 'state.json'} does not match {folder / 'tensors.pt'}: {e}") from None


# ---------------------------------------------------------------------------------------- manifests
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def _files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() or p.is_symlink())


def write_manifest(folder: str | os.PathLike) -> None:
    """Seal ``folder``: record the size and SHA-256 of every file in ``MANIFEST.json``."""
    folder = Path(folder)
    files = {name: {"size": (folder / name).stat().st_size, "sha256": _sha256(folder / name)}
             for name in _files(folder) if name != MANIFEST}
    (folder / MANIFEST).write_text(json.dumps({"format": FORMAT, "files": files}, indent=0))


def verify_manifest(folder: str | os.PathLike) -> None:
    """Raise :class:`CheckpointError` naming the file if ``folder`` differs from its manifest in any way
    (a missing, extra, truncated or changed file), or holds a pickle file."""
    folder = Path(folder)
    try:
        files = json.loads((folder / MANIFEST).read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{folder / MANIFEST} is missing or unreadable ({type(e).__name__})") from None
    present = set(_files(folder)) - {MANIFEST}
    for name in sorted(present):
        if name.endswith((".pkl", ".pickle")):
            raise CheckpointError(f"{folder / name}: a pickle file in a checkpoint is never loaded")
    extra = present - set(files)
    if extra:
        raise CheckpointError(f"{folder / sorted(extra)[0]} is not listed in {folder / MANIFEST}")
    for name, meta in files.items():
        path = folder / name
        if not path.is_file():
            raise CheckpointError(f"{path} is missing")
        size = path.stat().st_size
        if size != meta["size"]:
            raise CheckpointError(f"{path} has {size} bytes, {meta['size']} were written")
        if _sha256(path) != meta["sha256"]:
            raise CheckpointError(f"{path} has changed since it was written (checksum mismatch)")


# ---------------------------------------------------------------------------------------- the store
def _remove(path: Path) -> None:
    """Delete a file or folder tree; tolerates a half-deleted tree and a path that is gone."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def _replace_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class CheckpointStore:
    """Versioned checkpoints under ``root`` (``<run>/checkpoint``); see the module docstring.

    >>> import tempfile
    >>> store = CheckpointStore(Path(tempfile.mkdtemp()) / "checkpoint")
    >>> store.save(200, lambda d: (d / "x.txt").write_text("200")).name
    'step_000000000200'
    >>> store.save(400, lambda d: (d / "x.txt").write_text("400")).name
    'step_000000000400'
    >>> [p.name for p in store.versions()]
    ['step_000000000400', 'step_000000000200']
    >>> store.latest().name
    'step_000000000400'
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self._kept: Path | None = None  # the version this store last wrote or loaded (kept as a fallback)

    @staticmethod
    def name(step: int) -> str:
        return f"{PREFIX}{int(step):012d}"

    def versions(self) -> list[Path]:
        """The complete version folders, newest step first."""
        if not self.root.is_dir():
            return []
        found = [p for p in self.root.iterdir() if p.is_dir() and p.name.startswith(PREFIX)
                 and p.name[len(PREFIX):].isdigit()]
        return sorted(found, key=lambda p: int(p.name[len(PREFIX):]), reverse=True)

    def latest(self) -> Path | None:
        """The folder the pointer names (None if there is no pointer or it names nothing)."""
        try:
            name = (self.root / POINTER).read_text().strip()
        except (OSError, UnicodeDecodeError):
            return None
        path = self.root / name
        return path if name.startswith(PREFIX) and path.is_dir() else None

    def legacy(self) -> bool:
        """Whether ``root`` holds a checkpoint of the old, pickled layout (``checkpoint/state.pt``)."""
        return (self.root / "state.pt").exists()

    def save(self, step: int, write: Callable[[Path], Any]) -> Path:
        """Build version ``step`` with ``write(folder)``, seal it, publish it, then remove old versions."""
        self.root.mkdir(parents=True, exist_ok=True)
        final = self.root / self.name(step)
        tmp = self.root / f".tmp-{final.name}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        write(tmp)
        write_manifest(tmp)
        if final.exists():  # a version of this step from an abandoned attempt: move it out of the way
            os.replace(final, self.root / f".trash-{final.name}-{uuid.uuid4().hex[:8]}")
        os.replace(tmp, final)
        _replace_text(self.root / POINTER, final.name + "\n")
        previous, self._kept = self._kept, final
        self.cleanup(keep=[final] + ([previous] if previous is not None else []))
        return final

    def cleanup(self, keep: Iterable[Path]) -> None:
        """Remove every version but ``keep``, and leftovers of interrupted saves and deletions."""
        keep_names = {p.name for p in keep}
        for path in list(self.root.iterdir()) if self.root.is_dir() else []:
            if path.name.startswith(PREFIX) and path.name not in keep_names:
                trash = self.root / f".trash-{path.name}-{uuid.uuid4().hex[:8]}"
                try:
                    os.replace(path, trash)
                except OSError:
                    continue
                _remove(trash)
            elif path.name.startswith((".tmp-", ".trash-")) or (path.name.startswith(f".{POINTER}.")
                                                                 and path.name.endswith(".tmp")):
                _remove(path)

    def clear(self) -> None:
        """Forget every version (a fresh run in this folder): they are removed at its first save."""
        self._kept = None

    @staticmethod
    def step_of(folder: Path) -> int:
        """The step of a version folder (``step_000000000400`` → 400)."""
        return int(folder.name[len(PREFIX):])

    def load(self, read: Callable[[Path], Any], *, max_step: int | None = None) -> tuple[Any, Path] | None:
        """``(read(folder), folder)`` for the pointed-to version, or for the newest other valid one if it is
        corrupt (with a warning naming both); None if there is no checkpoint at all. With ``max_step``,
        only versions at that step or earlier count (a population whose seeds were saved one after the
        other resumes every seed at the step they all have)."""
        if self.legacy():
            raise CheckpointError(
                f"{self.root / 'state.pt'} is a checkpoint of the old pickled layout, which is not loaded "
                "(it could run code): resume it with the version that wrote it, or use training.resume=false"
            )
        latest = self.latest()
        order = ([latest] if latest is not None else []) + [v for v in self.versions() if v != latest]
        if max_step is not None:
            order = [v for v in order if self.step_of(v) <= max_step]
        if not order:
            return None
        problems = []
        for folder in order:
            try:
                verify_manifest(folder)
                value = read(folder)
            except CheckpointError as e:
                problems.append(str(e))
                continue
            if problems:
                warnings.warn(f"checkpoint unusable ({'; '.join(problems)}); resuming from {folder} instead",
                              RuntimeWarning, stacklevel=2)
            self._kept = folder
            return value, folder
        raise CheckpointError(f"no usable checkpoint in {self.root}: " + "; ".join(problems))


# ---------------------------------------------------------------------------------------- run lock
class RunLock:
    """An exclusive lock on a run folder (``<run>/.lock``, ``fcntl.flock``): the OS releases it when the
    holder exits or is killed, so a stale lock never blocks."""

    def __init__(self, run_dir: str | os.PathLike):
        self.path = Path(run_dir) / ".lock"
        self._file = None

    def acquire(self) -> "RunLock":
        f = open(self.path, "a+")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                f.close()
                raise
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise RunFolderBusy(f"the run folder {self.path.parent} is in use by {holder} (lock {self.path}); "
                               "wait for it to finish or use another folder") from None
        f.seek(0)
        f.truncate()
        f.write(f"process {os.getpid()} on {os.uname().nodename}\n")
        f.flush()
        self._file = f
        return self

    def release(self) -> None:
        if self._file is not None:
            self._file.close()  # closing drops the flock
            self._file = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


# ---------------------------------------------------------------------------------------- config diff
def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out if out else {prefix[:-1]: {}}
    return {prefix[:-1]: tree}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def config_differences(saved: dict, current: dict, *, allowed: Iterable[str] = RESUMABLE_KEYS) -> list[str]:
    """The dotted keys whose values differ between two config dicts, except ``allowed``."""
    a, b = _flatten(saved), _flatten(current)
    allowed = set(allowed)
    return [k for k in sorted(set(a) | set(b)) if k not in allowed and (k not in a or k not in b or not _same(a[k], b[k]))]


def check_resume_config(saved: dict, current: dict, *, source: str | os.PathLike) -> None:
    """Refuse to resume a checkpoint (``source``) written with another config, naming the first changed key."""
    diff = config_differences(saved, current)
    if diff:
        a, b = _flatten(saved), _flatten(current)
        key = diff[0]
        more = f" (and {len(diff) - 1} more: {', '.join(diff[1:4])}{'…' if len(diff) > 4 else ''})" if len(diff) > 1 else ""
        raise ResumeError(
            f"{key}={b.get(key, '<absent>')!r} differs from the checkpoint's {a.get(key, '<absent>')!r} in {source}"
            f"{more}; only {', '.join(sorted(RESUMABLE_KEYS))} may change on resume: "
            "use another run folder or training.resume=false"
        )


# ---------------------------------------------------------------------------------------- logs
def restore_csv_scalars(log_dir: str | os.PathLike, scalars: dict[str, Iterable]) -> None:
    """Make TorchRL's ``CSVLogger`` files under ``log_dir/scalars`` hold exactly ``scalars``
    (``{name: [(step, value), ...]}``, its checkpointed rows), in the format it writes; files of metrics
    not in ``scalars`` are removed. Call before the logger is created (it appends)."""
    root = Path(log_dir) / "scalars"
    if root.is_dir():
        for path in root.rglob("*.csv"):
            name = path.relative_to(root).with_suffix("").as_posix()
            if name not in scalars:
                path.unlink()
    for name, rows in scalars.items():
        path = root / f"{name}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(f"{step},{float(value)}\n" for step, value in rows))
        os.replace(tmp, path)


__all__ = [
    "CheckpointError",
    "CheckpointStore",
    "RESUMABLE_KEYS",
    "ResumeError",
    "RunFolderBusy",
    "RunLock",
    "check_resume_config",
    "config_differences",
    "load_state",
    "restore_csv_scalars",
    "save_state",
    "verify_manifest",
    "write_manifest",
]
