"""Checks of output folders shared by the bad-input and interruption tests."""

import hashlib
import json
import re
from pathlib import Path

from burstdepth.output_folder import MANIFEST


def tree(folder: Path) -> dict[str, str] | None:
    """Every file under ``folder`` by relative path with its SHA-256; None where the folder does not exist."""
    if not folder.exists():
        return None
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def staging_left(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if re.search(r"\.(partial|replaced)-", p.name)]


def assert_complete(out: Path) -> dict:
    """OUT is a complete result: every file is in its manifest with the recorded hash, and nothing else."""
    manifest = json.loads((out / MANIFEST).read_text())
    files = {name: entry["sha256"] for name, entry in manifest["files"].items()}
    assert files == {name: sha for name, sha in tree(out).items() if name != MANIFEST}
    return manifest
