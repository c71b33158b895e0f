"""shelfscan: reconstruct a shelf compartment's front-side distance map from depth images and tf."""

import hashlib
from functools import lru_cache
from pathlib import Path

__version__ = "0.1.0"


def source_digest(root: Path) -> str:
    """12 hex digits over the paths and contents of the Python sources under root."""
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:12]


@lru_cache(maxsize=1)
def code_version() -> str:
    """The release and a digest of this package's sources ("0.1.0+1a2b3c4d5e6f"): a sweep's store
    keys change with the code, so a sweep re-run after a change runs again instead of keeping rows
    that other code made; each row records the version of the worker that made it."""
    return f"{__version__}+{source_digest(Path(__file__).parent)}"
