"""Content-addressed caches under ``outputs/cache/<kind>/<hash>``, written atomically.

A cache entry is built in a temporary sibling directory and renamed into place only when
complete, so parallel jobs of a sweep share one entry and an interrupted job leaves
nothing that a later run would read: readers only look at final names, and a final name
exists only once everything in it was written.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from filelock import FileLock

TMP_PREFIX = ".tmp-"


def config_hash(obj: Any, length: int = 16) -> str:
    """A stable hash of a JSON-serialisable config (key order does not matter)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def cache_entry(cache_dir: str | os.PathLike, kind: str, key: str) -> Path:
    """Final path of the entry ``key`` of ``kind`` (it may not exist yet)."""
    return Path(cache_dir) / kind / key


@contextmanager
def atomic_directory(final: Path) -> Iterator[Path]:
    """Yield a temporary directory that becomes ``final`` when the block succeeds.

    If the block raises (or the process dies), the temporary directory is removed (or
    left under a ``.tmp-`` name that no reader uses). If another job created ``final``
    first, that entry is kept and ours is discarded.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f"{TMP_PREFIX}{final.name}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        os.rename(tmp, final)
    except OSError:
        if not final.exists():
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # another job won the race; its entry is equal


@contextmanager
def exclusive(final: Path) -> Iterator[None]:
    """An exclusive lock for building the entry ``final`` of ``<cache>/<kind>/``
    (the lock file is ``<cache>/locks/<kind>/<name>.lock``, out of the entries' way).

    The jobs of a sweep that need the same entry then build it once: the first holds the
    lock, the others wait and find the entry complete. (:mod:`filelock`: ``flock`` on
    Unix, ``LockFileEx`` on Windows; where the file system cannot lock, the atomic rename
    still keeps readers safe, only work is repeated.)
    """
    final = Path(final)
    locks = final.parent.parent / "locks" / final.parent.name
    locks.mkdir(parents=True, exist_ok=True)
    lock = FileLock(locks / f"{final.name}.lock")
    try:
        lock.acquire()
        locked = True
    except (OSError, NotImplementedError):  # no locking here: atomic renames alone
        locked = False
    try:
        yield
    finally:
        if locked:
            lock.release()


HASH_CHUNK = 1 << 22


def files_sha256(files: Mapping[Any, str | os.PathLike]) -> str:
    """``"sha256:<hex>"`` over the files (sorted by ``str(key)``, each key then its bytes),
    read in chunks so that hashing a large memory-mapped dataset keeps memory flat."""
    h = hashlib.sha256()
    for key in sorted(files, key=str):
        h.update(str(key).encode())
        with open(files[key], "rb") as f:
            while block := f.read(HASH_CHUNK):
                h.update(block)
    return "sha256:" + h.hexdigest()


def set_aside(entry: Path) -> None:
    """Remove a damaged cache entry: first renamed out of the readers' way, then deleted."""
    aside = entry.parent / f"{TMP_PREFIX}damaged-{entry.name}-{uuid.uuid4().hex[:8]}"
    os.rename(entry, aside)
    shutil.rmtree(aside, ignore_errors=True)


def replace_atomically(path: str | os.PathLike, write: Callable[[Path], Any]) -> None:
    """Have ``write(tmp)`` write a temporary sibling of ``path``, then rename it into place:
    a reader sees the old file or the new one, never half of one."""
    path = Path(path)
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}-{uuid.uuid4().hex[:8]}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON to ``path`` via a temporary file and an atomic replace."""
    text = json.dumps(obj, indent=2, default=str) + "\n"
    replace_atomically(path, lambda tmp: tmp.write_text(text))
