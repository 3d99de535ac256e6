"""Many bursts: every burst under a folder run as ``burstdepth run`` runs it, in parallel on Dask.

A burst is a sub-folder of ROOT holding images (or a ``frames/`` folder of them, as ``burstdepth synth``
writes; an ``intrinsics.json`` beside the images or the frames folder is used unless ``--intrinsics`` is
given), or a video file in ROOT; burst NAME writes ``OUT/NAME/``
exactly what ``run`` writes (all or nothing, with its manifest). The bursts are tasks of a Dask cluster: by
default a ``LocalCluster`` of worker processes with one thread each (NumPy, OpenCV and PyTorch limited to one
thread in each, so that they do not oversubscribe the cores), or an existing cluster by its scheduler's
address (its workers must see ROOT and OUT under the same paths). ``OUT/summary.json`` and
``OUT/summary.csv`` have one row per burst.
"""

import contextlib
import csv
import io
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .errors import BurstDepthError, BurstInputError
from .io import IMAGE_SUFFIXES, VIDEO_SUFFIXES
from .output_folder import MANIFEST, read_manifest

SUMMARY_FIELDS = ("name", "status", "frames", "seconds", "tracks", "reprojection_rms_px", "median_confidence",
                  "message")
_WHERE = ("frames", "out", "quiet")  # options that say where and how verbosely a result was written
_FILES = ("intrinsics", "weights")  # options that name a file
_SCHEDULER_TIMEOUT_S = 10  # to connect to an existing scheduler
_ONE_THREAD = {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


@dataclass(frozen=True)
class BurstTask:
    """One burst of a batch: its output name, the input ``run`` is given (a folder or a video file) and the
    intrinsics file found beside it, if any."""

    name: str
    source: Path
    intrinsics: Path | None = None


def _has_images(folder: Path) -> bool:
    return folder.is_dir() and any(child.is_file() and child.suffix.lower() in IMAGE_SUFFIXES
                                   for child in folder.iterdir())


def _folder_task(folder: Path) -> BurstTask | None:
    """The burst of a sub-folder: its images, or those of its frames/ folder; None where it has neither."""
    source = folder if _has_images(folder) else folder / "frames" if _has_images(folder / "frames") else None
    if source is None:
        return None
    intrinsics = next((candidate / "intrinsics.json" for candidate in (source, folder)
                       if (candidate / "intrinsics.json").is_file()), None)
    return BurstTask(folder.name, source, intrinsics)


@dataclass(frozen=True)
class BurstRow:
    """One row of the summary. status: "done" (run now), "complete" (an earlier complete result, with
    --resume) or "failed" (``message`` says why; otherwise it holds the run's warnings and notes)."""

    name: str
    status: str
    frames: int | None = None
    seconds: float | None = None
    tracks: int | None = None
    reprojection_rms_px: float | None = None
    median_confidence: float | None = None
    message: str = ""


def find_bursts(root: Path) -> list[BurstTask]:
    """The bursts under ROOT in name order: its sub-folders that hold images, and its video files.

    Raises:
        BurstInputError: ROOT is not a folder, holds images itself, or holds no burst.
    """
    root = Path(root)
    if not root.is_dir():
        raise BurstInputError(f"{root} is not a folder of bursts")
    entries = sorted(path for path in root.iterdir() if not path.name.startswith("."))
    if any(path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES for path in entries):
        raise BurstInputError(f"{root} holds images itself: give it to `burstdepth run`, or put each burst in a "
                              "sub-folder of its own")
    tasks = [task for task in (_folder_task(path) for path in entries if path.is_dir()) if task is not None]
    videos = [path for path in entries if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES]
    taken = {task.name for task in tasks}
    tasks += [BurstTask(path.stem if path.stem not in taken else path.name, path) for path in videos]
    if not tasks:
        raise BurstInputError(f"{root} holds no burst: no sub-folder of images ({', '.join(IMAGE_SUFFIXES)}) and "
                              f"no video ({', '.join(VIDEO_SUFFIXES)})")
    return sorted(tasks, key=lambda task: task.name)


def is_complete(folder: Path, options: dict | None = None) -> bool:
    """Whether ``folder`` holds a complete result: its manifest, every file it lists unchanged and, where
    ``options`` is given, made with those options (as the manifest records them; where and how verbosely it
    was written aside)."""
    try:
        manifest = read_manifest(folder, ())
        read_manifest(folder, list(manifest["files"]))
    except BurstInputError:
        return False
    if options is None:
        return True
    made_with = manifest.get("options", {})
    return all(_same_option(name, made_with.get(name), value) for name, value in options.items() if name not in _WHERE)


def _same_option(name: str, recorded, wanted) -> bool:
    """Whether an option recorded in a manifest is the one wanted (files compared by where they resolve to)."""
    if name in _FILES and recorded is not None and wanted is not None:
        return Path(recorded).resolve() == Path(wanted).resolve()
    return recorded == wanted


def _recorded_options(task: BurstTask, out_root: Path, run_options: dict) -> dict:
    """The options a run of ``task`` records in its manifest (cli.run_arguments with the task's intrinsics)."""
    from .cli import recorded_options, run_arguments

    return recorded_options(run_arguments(task.source, Path(out_root) / task.name, _with_intrinsics(task, run_options)))


def _with_intrinsics(task: BurstTask, run_options: dict) -> dict:
    """The run options, with the intrinsics file found beside the burst where none is given."""
    options = dict(run_options)
    if options.get("intrinsics") is None and task.intrinsics is not None:
        options["intrinsics"] = task.intrinsics
    return options


def row_from_result(name: str, folder: Path, status: str, seconds: float | None, messages: str = "") -> BurstRow:
    """The summary row of a complete result in ``folder``."""
    cameras = json.loads((folder / "cameras.json").read_text())
    depth = json.loads((folder / "depth.json").read_text())
    confidence = folder / "confidence.npy"
    median_confidence = float(np.median(np.load(confidence, allow_pickle=False))) if confidence.is_file() else None
    said = [*depth.get("warnings", []), *depth.get("notes", [])]
    return BurstRow(name, status, frames=len(cameras["frames"]), seconds=seconds, tracks=cameras["sparse"]["points"],
                    reprojection_rms_px=cameras["sparse"]["reprojection_rms_px"],
                    median_confidence=median_confidence, message=messages or "; ".join(said))


def _one_thread_each() -> None:
    """Keep this process's libraries to one thread each (a worker shares the machine with the others). torch is
    not imported for it (only the network needs torch): where it is not loaded yet, it reads OMP_NUM_THREADS
    when it is."""
    import cv2

    cv2.setNumThreads(1)
    torch = sys.modules.get("torch")
    if torch is None:
        os.environ["OMP_NUM_THREADS"] = "1"
    else:
        torch.set_num_threads(1)


def run_burst(task: BurstTask, out_root: Path, run_options: dict) -> BurstRow:
    """Run one burst into ``out_root/task.name`` as ``burstdepth run`` would, in this process; never raises.

    Args:
        run_options: values of ``run``'s options by destination name (cli.run_arguments).
    """
    from .cli import run_arguments, run_command

    _one_thread_each()
    out = Path(out_root) / task.name
    start = time.perf_counter()
    said = io.StringIO()
    try:
        with contextlib.redirect_stderr(said):
            run_command(run_arguments(task.source, out, _with_intrinsics(task, run_options)))
    except (BurstDepthError, OSError) as error:
        return BurstRow(task.name, "failed", seconds=time.perf_counter() - start, message=str(error))
    except Exception as error:  # a bug: reported in the row, the other bursts go on
        return BurstRow(task.name, "failed", seconds=time.perf_counter() - start,
                        message=f"unexpected {type(error).__name__}: {error}")
    notes = [line.removeprefix("note: ").removeprefix("warning: ") for line in said.getvalue().splitlines()
             if line.startswith(("note: ", "warning: "))]
    return row_from_result(task.name, out, "done", time.perf_counter() - start, "; ".join(notes))


def write_summary(out: Path, rows: list[BurstRow]) -> None:
    """OUT/summary.json and OUT/summary.csv, one row per burst in name order (each written atomically)."""
    rows = sorted(rows, key=lambda row: row.name)
    counts = {status: sum(row.status == status for row in rows) for status in ("done", "complete", "failed")}
    partial = out / ".summary.json.partial"
    partial.write_text(json.dumps({"bursts": len(rows), **counts, "rows": [asdict(row) for row in rows]}, indent=2))
    partial.replace(out / "summary.json")
    partial = out / ".summary.csv.partial"
    with open(partial, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=SUMMARY_FIELDS)
        writer.writeheader()
        for row in rows:
            writer.writerow({name: "" if value is None else value for name, value in asdict(row).items()})
    partial.replace(out / "summary.csv")


def check_batch_folder(out: Path, root: Path) -> None:
    """Raise BurstInputError unless OUT can receive a batch's results (empty, new, or an earlier batch's)."""
    out, root = Path(out), Path(root)
    if str(out) in ("", "."):
        raise BurstInputError("--out needs a folder name (not the current folder)")
    target = out.resolve()
    if target.exists() and not target.is_dir():
        raise BurstInputError(f"{out} exists and is not a folder: choose another --out")
    if target == root.resolve() or root.resolve().is_relative_to(target):
        raise BurstInputError(f"--out {out} is or holds the folder of bursts {root}: choose another folder")
    if target.is_dir() and any(target.iterdir()) and not (target / "summary.json").is_file() \
            and not any((child / MANIFEST).is_file() for child in target.iterdir() if child.is_dir()):
        raise BurstInputError(f"{out} holds files that are not a burstdepth batch: choose another --out, or empty it")


def _client(scheduler: str | None, workers: int | None):
    """A Dask client: of the cluster at ``scheduler``, or of a new LocalCluster of ``workers`` processes (default:
    one per core), one thread each."""
    import dask
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            return Client(scheduler, timeout=f"{_SCHEDULER_TIMEOUT_S}s")
        except (OSError, TimeoutError) as error:
            raise BurstInputError(f"--scheduler {scheduler}: cannot reach a Dask scheduler there ({error})") from None
    with dask.config.set({"distributed.nanny.pre-spawn-environ": _ONE_THREAD}):
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                               dashboard_address=":0")  # any free port: never the 8787 of a cluster already running
    return Client(cluster)


def run_batch(root: Path, out: Path, run_options: dict | None = None, workers: int | None = None,
              scheduler: str | None = None, resume: bool = False,
              on_row: Callable[[BurstRow], None] = lambda row: None) -> list[BurstRow]:
    """Run every burst under ROOT into OUT/<name>/ on Dask and write the summary (see the module docstring).

    Args:
        root: the folder of bursts (find_bursts).
        out: the output folder.
        run_options: ``run``'s options by destination name (cli.run_arguments; default: run's defaults).
        workers: processes of the LocalCluster (default: one per core); not with ``scheduler``.
        scheduler: address of an existing Dask scheduler ("tcp://host:8786").
        resume: skip the bursts whose output is complete (checked against its manifest) and was made with the
            same options; the others run again.
        on_row: called with each burst's row as it is known (skipped ones first).

    Returns:
        The rows, in name order.

    Raises:
        BurstInputError: no bursts, an unusable OUT, an unreachable scheduler or both workers and scheduler.
    """
    if scheduler is not None and workers is not None:
        raise BurstInputError("--workers sizes a local cluster: leave it out with --scheduler")
    if workers is not None and workers < 1:
        raise BurstInputError(f"--workers must be at least 1, got {workers}")
    tasks = find_bursts(root)
    check_batch_folder(out, root)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows, pending = [], []
    for task in tasks:
        if resume and is_complete(out / task.name, _recorded_options(task, out, run_options or {})):
            rows.append(row_from_result(task.name, out / task.name, "complete", None))
            on_row(rows[-1])
        else:
            pending.append(task)
    if pending:
        from dask.distributed import as_completed

        with _client(scheduler, workers) as client:
            futures = {client.submit(run_burst, task, out.resolve(), run_options or {}, pure=False): task
                       for task in pending}
            for future in as_completed(futures):
                try:
                    row = future.result()
                except Exception as error:  # the worker died (out of memory, a crash): the rest go on
                    row = BurstRow(futures[future].name, "failed", message=f"the worker running it died: {error}")
                rows.append(row)
                on_row(row)
    write_summary(out, rows)
    return sorted(rows, key=lambda row: row.name)
