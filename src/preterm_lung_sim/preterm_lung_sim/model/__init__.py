"""Model core: the paper's respiratory mechanics, pure Python/numpy/numba, no ROS.

numba's on-disk cache only notices edits to a function's own file, not to
the compiled functions it calls from other files. The cache directory is
therefore keyed by a hash of every source file of this package, so a changed
model never runs stale machine code (set NUMBA_CACHE_DIR to override).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def _source_hash() -> str:
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


if "NUMBA_CACHE_DIR" not in os.environ:
    _base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    os.environ["NUMBA_CACHE_DIR"] = str(_base / "preterm_lung_sim" / "numba" / _source_hash())
