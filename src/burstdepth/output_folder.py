"""Output folders written all or nothing.

A command writes its results into a hidden staging folder beside OUT (``.OUT.partial-<pid>-<random>``) and
moves it into place only when everything is written, with ``manifest.json`` (what made the result and every
file's size and SHA-256) as the mark of a complete result. An error, Ctrl-C or SIGTERM removes the staging
folder, so OUT is either as it was before or complete; a killed process leaves only the hidden staging folder,
which the next command writing beside it removes. An earlier result in OUT is replaced at the very end, and
only if it is a burstdepth result (it has a manifest) or OUT is an empty folder.
"""

import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

from . import __version__
from .errors import BurstInputError
from .held_signals import signals_held

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "burstdepth.output/1"
_STAGING_PATTERN = re.compile(r"^\.(?P<name>.+)\.(?P<kind>partial|replaced)-(?P<pid>\d+)-\w+$")


def check_output_folder(out: Path, inputs: Sequence[Path] = ()) -> None:
    """Raise BurstInputError unless OUT can receive a result.

    OUT must not be empty text, a file, an input's folder (the results would be read as frames next time) nor
    hold an input (replacing OUT would delete it); where it exists it must be empty or an earlier burstdepth
    result.
    """
    if str(out) in ("", "."):
        raise BurstInputError("--out needs a folder name (not the current folder)")
    target = Path(out).resolve()
    if target.exists() and not target.is_dir():
        raise BurstInputError(f"{out} exists and is not a folder: choose another --out")
    for given in inputs:
        source = Path(given).resolve()
        folder = source if source.is_dir() else source.parent
        if target == folder:
            raise BurstInputError(f"--out {out} is the folder of the input frames: the results would be read as "
                                  "frames next time; choose another folder")
        if source.is_relative_to(target):
            raise BurstInputError(f"--out {out} holds the input {given}: replacing it would delete the input; "
                                  "choose another folder")
    if target.is_dir() and any(target.iterdir()) and not (target / MANIFEST).is_file():
        raise BurstInputError(f"{out} holds files that are not a burstdepth result: choose another --out, or empty it")


def _sha256(path: Path) -> str:
    with open(path, "rb") as file:
        return hashlib.file_digest(file, "sha256").hexdigest()


def file_entry(path: Path) -> dict:
    """A manifest's record of one file: its size (bytes) and SHA-256."""
    return {"bytes": path.stat().st_size, "sha256": _sha256(path)}


def _manifest(folder: Path, command: str, inputs: Sequence[Path], options: dict) -> dict:
    files = sorted(p for p in folder.rglob("*") if p.is_file())
    with ThreadPoolExecutor(max_workers=2) as pool:  # hashlib releases the interpreter while it hashes
        entries = list(pool.map(file_entry, files))
    return {"format": MANIFEST_FORMAT, "version": __version__, "command": command,
            "inputs": [str(Path(p).resolve()) for p in inputs], "options": options,
            "files": {str(p.relative_to(folder)): entry for p, entry in zip(files, entries)}}


def _remove_stale_staging(parent: Path) -> None:
    """Remove the staging folders that killed processes left in ``parent``; an earlier result a process was
    killed while replacing goes back in place if nothing took it."""
    for entry in parent.iterdir() if parent.is_dir() else ():
        match = _STAGING_PATTERN.match(entry.name)
        if match is None or not entry.is_dir():
            continue
        try:
            os.kill(int(match["pid"]), 0)
        except ProcessLookupError:
            target = parent / match["name"]
            if match["kind"] == "replaced" and not target.exists():
                entry.rename(target)
            else:
                shutil.rmtree(entry, ignore_errors=True)
        except PermissionError:  # alive, another user's
            pass


@contextmanager
def staged_output(out: Path, command: str, inputs: Sequence[Path] = (), options: dict | None = None
                  ) -> Iterator[Path]:
    """Give a staging folder to write a result into; move it into place as OUT when the block ends normally.

    Args:
        out: the folder the result goes to (checked by :func:`check_output_folder` first).
        command: the subcommand that writes it, for the manifest.
        inputs: the paths the result was made from (OUT may not lie among them).
        options: the command's settings, for the manifest (JSON values).

    Yields:
        The staging folder.

    Raises:
        BurstInputError: OUT cannot receive a result, or its parent folder cannot be written.
    """
    check_output_folder(out, inputs)
    target = Path(out).resolve()
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_staging(parent)
        staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-{os.getpid()}-", dir=parent))
    except OSError as error:
        raise BurstInputError(f"cannot write beside {out} ({error.strerror or error})") from None
    try:
        yield staging
        manifest = _manifest(staging, command, inputs, options or {})
        (staging / MANIFEST).write_text(json.dumps(manifest, indent=2))
        with signals_held():  # OUT is never left half replaced
            _move_into_place(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _move_into_place(staging: Path, target: Path) -> None:
    """Replace ``target`` (absent, empty, or an earlier result) by ``staging``; the earlier one goes last."""
    if not target.exists():
        staging.rename(target)
        return
    if not any(target.iterdir()):
        target.rmdir()
        staging.rename(target)
        return
    earlier = Path(tempfile.mkdtemp(prefix=f".{target.name}.replaced-{os.getpid()}-", dir=target.parent))
    earlier.rmdir()
    target.rename(earlier)
    staging.rename(target)
    shutil.rmtree(earlier, ignore_errors=True)


def read_manifest(out: Path, needed: Sequence[str]) -> dict:
    """The manifest of a complete result in OUT, checked against the files ``needed`` (their sizes and SHA-256).

    Raises:
        BurstInputError: OUT is not a complete burstdepth result, or a needed file is missing or was changed.
    """
    path = Path(out) / MANIFEST
    if not path.is_file():
        raise BurstInputError(f"{out} is not a complete burstdepth result (no {MANIFEST}): give the output folder of "
                              "`burstdepth run`")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise BurstInputError(f"{path} is unreadable ({error})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT \
            or not isinstance(manifest.get("files"), dict):
        raise BurstInputError(f"{path} is not a burstdepth manifest")
    for name in needed:
        entry, file = manifest["files"].get(name), Path(out) / name
        if entry is None:
            raise BurstInputError(f"{out} has no {name}" + (" (a --depth-only result)" if name.endswith(".png") else ""))
        if not file.is_file() or file_entry(file) != entry:
            raise BurstInputError(f"{file} is missing or was changed after the run: the result is inconsistent")
    return manifest


def add_to_result(out: Path, name: str, write: Callable[[Path], None]) -> Path:
    """Write one more file into a complete result (``write(path)``, into a hidden name first) and record it in
    the manifest; returns its path."""
    final = Path(out) / name
    partial = final.with_name(f".partial-{final.name}")  # the file type stays the name's ending
    try:
        write(partial)
        partial.replace(final)
    finally:
        partial.unlink(missing_ok=True)
    manifest_path = Path(out) / MANIFEST
    manifest = json.loads(manifest_path.read_text())
    manifest["files"][name] = file_entry(final)
    staged = manifest_path.with_name(f".{MANIFEST}.partial")
    staged.write_text(json.dumps(manifest, indent=2))
    staged.replace(manifest_path)
    return final
