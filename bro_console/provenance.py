"""Which code produced a result: the git commit of the checkout this package runs from.

One lookup for every record that names its code (session rows, experiment runs). It sits at the bottom
of the package: it imports nothing of bro_console.
"""

from __future__ import annotations

import subprocess
from pathlib import Path


def code_git_commit() -> str | None:
    """Full SHA of HEAD of the checkout this package runs from (``-dirty`` if tracked files differ), or None.

    None when the package is not a tracked file of a git checkout (an installed copy inside some other
    repository must not report that repository's commit) or git is unavailable.
    """
    package_dir = Path(__file__).resolve().parent
    try:
        subprocess.run(["git", "ls-files", "--error-unmatch", Path(__file__).name], cwd=package_dir,
                       capture_output=True, timeout=5, check=True)
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=package_dir, capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--"], cwd=package_dir, capture_output=True,
                               timeout=5).returncode != 0
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{sha}-dirty" if dirty else sha
