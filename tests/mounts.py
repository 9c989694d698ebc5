"""Real filesystems that fail, for the disk-fault tests: :func:`tmpfs` mounts a small tmpfs (``size=256k``: it
fills; ``ro``: nothing can be created) for the length of a ``with`` block and unmounts it after, even on failure.
It needs root and ``mount``; where the machine refuses, the test is skipped with the reason."""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest


@contextlib.contextmanager
def tmpfs(path: Path, options: str) -> Iterator[Path]:
    """A tmpfs mounted at ``path`` (made if missing) with the mount ``options`` for the block."""
    path.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True,
                            text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({result.stderr.strip() or result.returncode}): the disk-fault "
                    "tests need root and mount")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=True)
