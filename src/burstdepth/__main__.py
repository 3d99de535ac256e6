"""The ``burstdepth`` command (and ``python -m burstdepth``): the process's own settings, then the command line.

Two settings hold for the whole process, so the command makes them and the library does not (measured
effects: docs/findings.md, "The command's process"):

- OpenMP's wait policy PASSIVE: the pipeline runs OpenCV and file-writing threads beside torch's, and OpenMP's
  default active wait keeps torch's idle workers spinning on the cores those threads need. OpenMP reads it
  when torch loads it (the command imports torch only where the network runs), so it is set before the
  command line is imported; a user's own setting is kept.
- glibc's malloc keeps the memory the process frees and gives every thread one heap, and the kernel gives the
  process no transparent huge pages: the pipeline allocates and frees big arrays over and over, and a fresh
  page is dear (the kernel zeroes it on first touch; a fresh 2 MB huge page more so). The process's memory
  then stays at its peak until it exits. No-op where malloc is not glibc's or the kernel not Linux.
"""

import ctypes
import os
import platform
import sys


def main() -> int:
    """Set the process's options, then run the command line (cli.main) on the process's arguments."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    _keep_freed_memory()
    try:
        from .cli import main as run_command  # torch, where it runs, is imported after the wait policy
    except KeyboardInterrupt:  # Ctrl-C while the command starts, before cli.main handles it
        print("burstdepth: interrupted", file=sys.stderr)
        return 130
    return run_command()


def _keep_freed_memory() -> None:
    """glibc: large blocks from the heap, freed memory kept there, one heap for all threads; Linux: no
    transparent huge pages for this process."""
    if platform.libc_ver()[0] != "glibc":
        return
    try:
        libc = ctypes.CDLL(None)
        mallopt, prctl = libc.mallopt, libc.prctl
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_max, m_arena_max = -1, -4, -8  # <malloc.h>
    pr_set_thp_disable = 41  # <linux/prctl.h>
    mallopt(m_mmap_max, 0)  # no mmap for large blocks: they come from the heap ...
    mallopt(m_trim_threshold, 2**31 - 1)  # ... freed memory stays there (up to 2 GiB free at its top) ...
    mallopt(m_arena_max, 1)  # ... and there is one heap for all threads
    prctl(pr_set_thp_disable, 1, 0, 0, 0)


if __name__ == "__main__":
    sys.exit(main())
