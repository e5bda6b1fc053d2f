"""Crash-safe writes shared by every stage: nothing is ever half-written under its final name.

A folder `final` is replaced in four steps, each a single rename or removal, so a kill at any
instruction leaves one of these states, which `recover_directory` resolves on the next start:

    1. write every file into `.{name}.tmp-XXXX` and fsync it   kill: tmp is incomplete -> removed
    2. rename tmp -> `.{name}.new`      (the commit point)     kill: .new is complete -> swapped in
    3. rename `final` -> `.{name}.old`  (when `final` exists)  kill: final missing, .new -> final
    4. rename `.{name}.new` -> `final`, remove `.{name}.old`   kill: .old left over -> removed

So a reader (or a resumed training run) sees either the previous complete folder or the new one,
never nothing. One writer per folder at a time: the hidden names are fixed per `final`.
"""

from __future__ import annotations

import glob
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

_SIBLING = re.compile(r"^\.(?P<name>.+)\.(?P<kind>new|old|tmp-.+)$")


def _new(final: Path) -> Path:
    return final.with_name(f".{final.name}.new")


def _old(final: Path) -> Path:
    return final.with_name(f".{final.name}.old")


def _fsync_path(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(folder: Path) -> None:
    """Flush every file of `folder` and the folder itself, so the commit rename never makes a folder
    final whose data are still only in the page cache (a power cut, not only a kill)."""
    for p in folder.rglob("*"):
        if p.is_file():
            _fsync_path(p)
    _fsync_path(folder, directory=True)


def _swap_in(final: Path) -> None:
    """Steps 3-4: put the complete `.new` under `final`, then drop the previous folder."""
    new, old = _new(final), _old(final)
    if final.exists():
        if old.exists():  # a left-over from an earlier interrupted swap; `final` is complete
            shutil.rmtree(old)
        os.replace(final, old)
    os.replace(new, final)
    _fsync_path(final.parent, directory=True)
    shutil.rmtree(old, ignore_errors=True)


def recover_directory(final: str | os.PathLike, clean_tmp: bool = True) -> list[str]:
    """Finish or undo an interrupted `atomic_directory(final, ...)`; returns what was done (one line each).

    `.new` (complete, committed) is swapped in; an `.old` next to a present `final` is removed, and
    one without it is put back (a swap from an older version of this code); with `clean_tmp`, the
    incomplete `.tmp-*` folders are removed (only safe when no other process writes `final` now).
    """
    final = Path(final)
    done: list[str] = []
    if not final.parent.is_dir():
        return done
    if clean_tmp:
        for p in sorted(final.parent.glob(f".{glob.escape(final.name)}.tmp-*")):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            done.append(f"removed the incomplete {p.name}")
    new, old = _new(final), _old(final)
    if new.is_dir():
        _swap_in(final)
        done.append(f"completed the interrupted swap of {final.name} (the committed {new.name} is now {final.name})")
    elif old.is_dir():
        if final.exists():
            shutil.rmtree(old)
            done.append(f"removed the replaced {old.name}")
        else:
            os.replace(old, final)
            done.append(f"restored {final.name} from {old.name}")
    return done


def recover_parent(parent: str | os.PathLike) -> list[str]:
    """`recover_directory` for every folder of `parent` that has hidden swap siblings."""
    parent = Path(parent)
    if not parent.is_dir():
        return []
    names = sorted({m["name"] for p in parent.iterdir() if (m := _SIBLING.match(p.name))})
    return [line for n in names for line in recover_directory(parent / n)]


def atomic_directory(final: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Fill a hidden temporary sibling folder with `write(tmp)`, then make it `final` (module docstring).

    An existing `final` is swapped out and removed only after the new folder is committed, so a
    reader sees either the old complete folder or the new one. On an error inside `write` the
    temporary folder is removed and the old `final` is left untouched.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    recover_directory(final, clean_tmp=False)  # a committed .new of a killed writer goes in first
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        write(tmp)
        _fsync_tree(tmp)
        os.replace(tmp, _new(final))  # step 2, the commit point
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _swap_in(final)
    return final


def atomic_write_lines(path: str | os.PathLike, text: str) -> None:
    """Replace the text file `path` by `text` through a fsynced temporary sibling and one rename."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
