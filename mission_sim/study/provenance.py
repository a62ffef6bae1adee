"""Which code a study run flew: the git commit of the checkout the packages come from.

A study's results are only as good as the record of what produced them (a frozen world is a
commit), so every ``done.json`` names it. Results, docs and the study's own output do not
count towards "dirty": a study writes its results into the checkout while it runs.
"""

from __future__ import annotations

import subprocess
from importlib import metadata
from pathlib import Path

__all__ = ["CODE_PATHS", "code_version"]

# What decides a run's outcome: the packages, the schema and the pinned dependencies.
CODE_PATHS = ("service", "mission_sim", "labeling_api", "migrations", "pyproject.toml")
DISTRIBUTION = "ipp-ground-station"


def _git(root: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def code_version(root: Path | None = None) -> str | None:
    """``"<commit>"`` of the git checkout at ``root`` (default: the one holding this
    package), ``"<commit>+dirty"`` where its code (CODE_PATHS, new files too) differs from
    that commit, ``"<distribution> <version>"`` where the package is installed from no
    checkout, None where neither is known."""
    root = root or Path(__file__).resolve().parents[2]
    top = _git(root, "rev-parse", "--show-toplevel")
    commit = _git(root, "rev-parse", "--verify", "HEAD")
    # The checkout must be the package's own, not one that merely holds its environment.
    if top and commit and Path(top).resolve() == root.resolve():
        changed = _git(root, "status", "--porcelain", "--", *CODE_PATHS)
        return commit if changed == "" else f"{commit}+dirty"
    try:
        return f"{DISTRIBUTION} {metadata.version(DISTRIBUTION)}"
    except metadata.PackageNotFoundError:
        return None
