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

import contextlib
import errno
import fcntl
import hashlib
import json
import math
import os
import re
import shutil
import stat
import tempfile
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
    "training.fork_from",  # read only when the run folder has no checkpoint of its own
    "logger.progress_bar",
    "logger.log_interval",
    "experiment_name",
})

#: Config keys added after checkpoints were first written, each with the value that does what the code did
#: before the key existed: a checkpoint without the key resumes under that value (and only that value).
ADDED_KEYS = {
    "training.timeouts": "drop",  # time-outs were always dropped before the option (paper III-G)
    "training.fused_adam": False,  # checkpoints before the option were written by the single-tensor Adam
    "agent.bootstrap_masks": "transition",  # a mask per transition, as before the option
    "agent.network.prior_joint_hidden": None,  # the prior was always f's architecture before the option
    "agent.target_action": "member",  # each member's own Double DQN action, as before the option
}


class CheckpointError(RuntimeError):
    """A checkpoint folder that is missing, incomplete or corrupt (the message names the file)."""


class ResumeError(ValueError):
    """A checkpoint that this config may not continue (the message names the key)."""


class RunFolderError(RuntimeError):
    """A run folder this code may not write in: a link where it writes a file, no space left, read-only."""


class RunFolderBusy(RunFolderError):
    """Another live process holds the run folder's lock."""


class NoSpaceError(RunFolderError):
    """A write failed because the file system is full (or the process' file-size limit was reached)."""


#: errno values that mean "the disk (or quota, or ``ulimit -f``) is full"
NO_SPACE = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def no_space(folder: str | os.PathLike, e: BaseException | None = None) -> NoSpaceError:
    """The one-line error of a write that found the file system full."""
    why = f" ({os.strerror(e.errno)})" if isinstance(e, OSError) and e.errno else ""
    return NoSpaceError(f"no space left in {folder}{why}: free some space (or use another folder) and run "
                        "the same command again; the files written before are intact")


def _is_no_space(e: BaseException) -> bool:
    # torch.save reports a failed write as a RuntimeError from its zip writer ("unexpected pos ..."), without errno
    return (isinstance(e, OSError) and e.errno in NO_SPACE) or (
        isinstance(e, RuntimeError) and ("unexpected pos" in str(e) or "file write failed" in str(e)))


def refuse_links(path: str | os.PathLike, *, inside: bool = False) -> None:
    """Raise :class:`RunFolderError` if ``path`` is a symbolic link (with ``inside``: or holds one at any
    depth): a folder this code writes in must be the run folder's own, never a link to elsewhere."""
    path = Path(path)
    if path.is_symlink():
        raise RunFolderError(f"{path} is a symbolic link: a run folder's files are written only inside it; "
                             "remove the link or use another run folder")
    if inside and path.is_dir():
        for top, dirs, files in os.walk(path):  # followlinks=False: a link is seen, never entered
            for name in dirs + files:
                if os.path.islink(os.path.join(top, name)):
                    refuse_links(os.path.join(top, name))


@contextlib.contextmanager
def replacing(path: str | os.PathLike, mode: str = "w", **open_kw):
    """Open a fresh temporary file beside ``path`` and, once the block succeeds, rename it over ``path``.

    The temporary file gets a new random name, created with ``O_CREAT | O_EXCL | O_NOFOLLOW``
    (:func:`tempfile.mkstemp`), so a file or link already in the folder is never opened, and the rename
    replaces a link at ``path`` itself, never what it points to. On any failure the temporary file is
    removed and ``path`` is left as it was; a full disk raises :class:`NoSpaceError` naming the folder.
    """
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise _write_error(path, e) from None
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # the permissions open() would give, not mkstemp's 0600
        with os.fdopen(fd, mode, **open_kw) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if _is_no_space(e):
            raise no_space(path.parent, e) from None
        raise


def _write_error(path: Path, e: OSError) -> BaseException:
    """The one-line error of a file that cannot be created in its folder (full, read-only, missing)."""
    if e.errno in NO_SPACE:
        return no_space(path.parent, e)
    if e.errno in (errno.EACCES, errno.EROFS, errno.EPERM, errno.ENOENT, errno.ENOTDIR):
        return RunFolderError(f"cannot write {path.name} in {path.parent} ({os.strerror(e.errno)})")
    return e


def _size(n: float) -> str:
    """A byte count for a message: ``1.5 GB``."""
    for unit in ("bytes", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} PB"


#: the files that make a folder a (single) run folder
RUN_FILES = ("checkpoint", "metrics.csv", "agent.pt", "train_log.csv")


def _holds_run(folder: Path) -> str | None:
    return next((name for name in RUN_FILES if os.path.lexists(folder / name)), None)


def check_run_layout(run_dir: str | os.PathLike, dirs: Iterable[str | os.PathLike], *, population: bool,
                     agent: str) -> None:
    """Refuse (:class:`ResumeError`, as a changed key on resume) to train in ``run_dir`` when it holds runs
    of another layout: a single run's files in a population's folder, a population's seed folders
    (``<agent>_seed<s>``) under a single run, or another agent's seed folders under a population. A
    population of some of the same agent's seeds is allowed (a population regrouped at a checkpoint)."""
    run_dir, dirs = Path(run_dir), {Path(d) for d in dirs}
    if not run_dir.is_dir():
        return
    seed_runs = sorted(p.name for p in run_dir.iterdir() if re.fullmatch(r"[A-Za-z0-9]+_seed\d+", p.name)
                       and p.is_dir() and not p.is_symlink() and _holds_run(p) and p not in dirs)
    how = "use another run folder or training.resume=false"
    if population:
        own = _holds_run(run_dir)
        if own:
            raise ResumeError(f"{run_dir} holds a single run (its {own}): a population (training.seeds) would train "
                              f"its seeds in folders beside it; train it as a single run (seed=...), or {how}")
        other = [n for n in seed_runs if n.split("_seed")[0] != agent]
        if other:
            raise ResumeError(f"{run_dir} holds the runs {', '.join(other)} of another agent: agent.name={agent!r} "
                              f"would train beside them; {how}")
    elif seed_runs:
        raise ResumeError(f"{run_dir} holds a population's runs ({', '.join(seed_runs)}): a single run would train "
                          f"in its root; resume it with the training.seeds it was trained with, or {how}")


def write_replacing(path: str | os.PathLike, data: str | bytes) -> None:
    """Write ``data`` to ``path`` through :func:`replacing` (never through a link, never half-written)."""
    with replacing(path, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)


def is_temporary(name: str, of: Iterable[str] | None = None) -> bool:
    """Whether ``name`` is a temporary file: any ``*.tmp`` (earlier versions wrote ``<file>.tmp``), or with
    ``of``, one of :func:`replacing`'s (``.<file>.<random>.tmp``) for one of these files."""
    if of is None:
        return name.endswith(".tmp")
    return name.endswith(".tmp") and any(name.startswith(f".{target}.") for target in of)


def remove_temporaries(folder: str | os.PathLike, of: Iterable[str] | None = None) -> None:
    """Remove the temporary files of :func:`replacing` (``of``: of these file names) that killed writers
    left in ``folder`` (not recursive; a link is removed, never followed)."""
    folder = Path(folder)
    of = None if of is None else list(of)
    if folder.is_dir() and not folder.is_symlink():
        for p in folder.iterdir():
            if is_temporary(p.name, of) and (p.is_symlink() or p.is_file()):
                p.unlink(missing_ok=True)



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
    except (OSError, ValueError, UnicodeDecodeError, RecursionError) as e:
        raise CheckpointError(f"{folder / 'state.json'} is not a checkpoint state: "
                              f"{'nested too deeply' if isinstance(e, RecursionError) else e}") from None
    try:
        tensors = torch.load(folder / "tensors.pt", map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to read is a corrupt file
        raise CheckpointError(f"{folder / 'tensors.pt'} is not a tensor file: {type(e).__name__}: {e}") from None
    try:
        return _decode(doc["state"], tensors)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, RecursionError) as e:
        why = "nested too deeply" if isinstance(e, RecursionError) else f"{type(e).__name__}: {e}"
        raise CheckpointError(f"{folder / 'state.json'} does not match {folder / 'tensors.pt'}: {why}") from None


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
    write_replacing(path, text)  # a fresh ".LATEST.<random>.tmp", renamed over the pointer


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

    def save(self, step: int, write: Callable[[Path], Any], *, need_bytes: int = 0) -> Path:
        """Build version ``step`` with ``write(folder)``, seal it, publish it, then remove old versions.

        With ``need_bytes`` (about what ``write`` writes), a file system with less free space is refused
        before anything is written (:class:`NoSpaceError`: a memory-mapped write to a full tmpfs would
        kill the process with SIGBUS); a write that finds it full all the same removes its half-built
        version and raises :class:`NoSpaceError` too. The published versions are untouched either way."""
        refuse_links(self.root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise _write_error(self.root / POINTER, e) from None
        free = shutil.disk_usage(self.root).free
        if need_bytes and free < need_bytes:
            raise NoSpaceError(f"no space left in {self.root}: the checkpoint at step {step} needs about "
                               f"{_size(need_bytes)} and {_size(free)} are free; free some space (or use "
                               "another folder) and run the same command again; the files written before are intact")
        final = self.root / self.name(step)
        tmp = self.root / f".tmp-{final.name}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()  # a fresh name, created here: nothing in it was placed by anyone else
        try:
            write(tmp)
            write_manifest(tmp)
        except BaseException as e:
            _remove(tmp)
            if _is_no_space(e):
                raise no_space(self.root, e) from None
            raise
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
        # never through a link (O_NOFOLLOW) and never a file with other names (a hard link): the lock file
        # is truncated and rewritten below, which must not reach a file outside the run folder
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
        except OSError as e:
            if e.errno == errno.ELOOP or self.path.is_symlink():
                raise RunFolderError(f"the lock file {self.path} is a symbolic link: it is never opened; "
                                     "remove it or use another run folder") from None
            if e.errno in NO_SPACE:
                raise no_space(self.path.parent, e) from None
            if e.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
                raise RunFolderError(f"cannot write in {self.path.parent} ({os.strerror(e.errno)}): "
                                     "use a writable run folder") from None
            raise
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            os.close(fd)
            raise RunFolderError(f"the lock file {self.path} is not a plain file of its own ("
                                 f"{'a hard link' if stat.S_ISREG(st.st_mode) else 'not a regular file'}): "
                                 "it is never written; remove it or use another run folder")
        f = os.fdopen(fd, "a+")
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
        try:
            f.seek(0)
            f.truncate()
            f.write(f"process {os.getpid()} on {os.uname().nodename}\n")
            f.flush()
        except OSError as e:
            f.close()
            if e.errno in NO_SPACE:
                raise no_space(self.path.parent, e) from None
            raise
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


def config_changes(saved: dict, current: dict, *, allowed: Iterable[str] = RESUMABLE_KEYS) -> dict[str, list]:
    """``{dotted key: [saved value, current value]}`` for every key whose value differs between two config
    dicts, except ``allowed`` (what a fork, ``training.fork_from``, changes of the run it starts from)."""
    a, b = _flatten(saved), _flatten(current)
    a.update({k: v for k, v in ADDED_KEYS.items() if k not in a and k in b})  # an older checkpoint's behaviour
    allowed = set(allowed)
    return {k: [a.get(k, "<absent>"), b.get(k, "<absent>")] for k in sorted(set(a) | set(b))
            if k not in allowed and (k not in a or k not in b or not _same(a[k], b[k]))}


def config_differences(saved: dict, current: dict, *, allowed: Iterable[str] = RESUMABLE_KEYS) -> list[str]:
    """The dotted keys whose values differ between two config dicts, except ``allowed``."""
    return list(config_changes(saved, current, allowed=allowed))


def check_resume_config(saved: dict, current: dict, *, source: str | os.PathLike) -> None:
    """Refuse to resume a checkpoint (``source``) written with another config, naming the first changed key."""
    diff = config_differences(saved, current)
    if diff:
        a, b = _flatten(saved), _flatten(current)
        key = diff[0]
        more = f" (and {len(diff) - 1} more: {', '.join(diff[1:4])}{'…' if len(diff) > 4 else ''})" if len(diff) > 1 else ""
        if key in ADDED_KEYS and key not in a:  # written before the key existed: it ran as the key's old value
            raise ResumeError(
                f"{key}={b.get(key)!r}, but the checkpoint in {source} was written before {key} existed, by code "
                f"that ran as {key}={ADDED_KEYS[key]!r}: resume it with {key}={ADDED_KEYS[key]!r}{more}, or use "
                "another run folder or training.resume=false"
            )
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
    # the logger opens its files through any link (appending): no folder or file under logs/ may be a link;
    # temporary files (of a rewrite that was killed, or placed there) are removed, never opened
    refuse_links(log_dir)
    for top, _, _ in os.walk(log_dir):
        remove_temporaries(top)
    refuse_links(log_dir, inside=True)
    root = Path(log_dir) / "scalars"
    if root.is_dir():
        for path in root.rglob("*.csv"):
            name = path.relative_to(root).with_suffix("").as_posix()
            if name not in scalars:
                path.unlink()
    for name, rows in scalars.items():
        path = root / f"{name}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_replacing(path, "".join(f"{step},{float(value)}\n" for step, value in rows))


__all__ = [
    "CheckpointError",
    "CheckpointStore",
    "RESUMABLE_KEYS",
    "config_changes",
    "ADDED_KEYS",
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
