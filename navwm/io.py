"""Crash-safe writes shared by every stage: nothing is ever half-written under its final name."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path


def atomic_directory(final: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Fill a hidden temporary sibling folder with `write(tmp)`, then rename it to `final`.

    An existing `final` is swapped out and removed only after the new folder is in place, so a
    reader sees either the old complete folder or the new one. On any error the temporary folder
    is removed and the old `final` is left untouched.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        write(tmp)
        if final.exists():
            old = final.with_name(f".{final.name}.old-{os.getpid()}")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
