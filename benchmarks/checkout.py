"""Another commit's tree beside this one, for timing both in one run."""

from __future__ import annotations

import os
import subprocess
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def checkout(rev: str, *paths: str) -> tuple[str, str]:
    """Commit ``rev`` (``paths`` of it, or the whole tree) extracted into a
    fresh temporary directory: (directory, full commit hash)."""
    sha = subprocess.run(
        ["git", "-C", ROOT, "rev-parse", rev], capture_output=True, text=True, check=True
    ).stdout.strip()
    base = tempfile.mkdtemp(prefix="jaxflock-baseline-")
    archive = subprocess.run(["git", "-C", ROOT, "archive", sha, *paths], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", base], input=archive, check=True)
    return base, sha
