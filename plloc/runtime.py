"""Process-wide runtime settings: where compiled kernels are cached, and thread counts.

plloc's line detector is compiled by numba on first use. Its cache goes to a user cache
folder (``$PLLOC_CACHE_DIR``, else ``$XDG_CACHE_HOME/plloc``, else ``~/.cache/plloc``),
never into the installed package: pip does not own files it did not install, so a cache
inside ``site-packages/plloc`` would outlive an uninstall and shadow the next install.
"""

from __future__ import annotations

import functools
import logging
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

logger = logging.getLogger(__name__)


def cache_dir() -> Path:
    """plloc's user cache folder (created on demand by the users of it)."""
    if os.environ.get("PLLOC_CACHE_DIR"):
        return Path(os.environ["PLLOC_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "plloc"


# The data of this repository's benchmarks, training configs and tests (evaluation scenes,
# training images, ALIKED teachers): a folder ``shared/data`` next to the checkout, unless
# $PLLOC_DATA (or a script's --data-root) says otherwise. The one place that names it.
_DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def data_root(override: str | Path | None = None) -> Path:
    """The data folder: ``override`` (a ``--data-root`` flag), else ``$PLLOC_DATA``, else
    ``../shared/data`` beside the repository. Training configs write it as ``${PLLOC_DATA}``."""
    if override:
        return Path(override)
    if os.environ.get("PLLOC_DATA"):
        return Path(os.environ["PLLOC_DATA"])
    return _DEFAULT_DATA


def configure_numba_cache() -> Path:
    """Point numba's on-disk cache at ``cache_dir()/numba`` unless the user chose one
    (``NUMBA_CACHE_DIR``). Called when plloc is imported, before numba compiles anything."""
    target = os.environ.get("NUMBA_CACHE_DIR") or str(cache_dir() / "numba")
    os.environ["NUMBA_CACHE_DIR"] = target
    if "numba" in sys.modules:  # imported before plloc: its config was read already
        import numba

        numba.config.CACHE_DIR = target
    return Path(target)


def configure_threads() -> None:
    """OpenMP threads that wait (between parallel regions) sleep instead of spinning
    (``OMP_WAIT_POLICY=PASSIVE`` unless the user set it): when another process shares the
    cores, spinning threads slowed plloc's extraction 2x against OpenCV's 1.4x (docs/benchmarks.md,
    *Extraction*). Takes effect only when set before torch loads its OpenMP runtime."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


class Terminated(KeyboardInterrupt):
    """SIGTERM turned into an exception by ``exit_cleanly_on_sigterm`` (a KeyboardInterrupt, so
    that code which cleans up after Ctrl-C cleans up after ``kill`` too)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def exit_cleanly_on_sigterm() -> None:
    """Command-line runs: SIGTERM (``kill``, a job scheduler's stop) raises ``Terminated`` in
    the main thread, so the command stops like after Ctrl-C (one line, no stack dump, resumable)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)


def import_pycolmap():
    """``import pycolmap`` without its side effect on SIGTERM.

    pycolmap's module initialisation installs glog's failure signal handler, which also
    catches SIGTERM: a ``kill`` then prints a native stack trace, and a multi-threaded
    process (a training run) was seen to hang in it instead of exiting. On the first import
    this puts back the SIGTERM handling the process had before (the default, or
    ``exit_cleanly_on_sigterm``'s); the crash signals keep glog's handler.
    """
    if "pycolmap" in sys.modules:
        return sys.modules["pycolmap"]
    main = threading.current_thread() is threading.main_thread()
    before = signal.getsignal(signal.SIGTERM) if main else None
    import pycolmap

    if main and before is not None:
        signal.signal(signal.SIGTERM, before)
    return pycolmap


def hugepages_available() -> bool:
    """glibc >= 2.35 with transparent huge pages in madvise or always mode."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()
        major, minor = (int(v) for v in version.split(".")[:2])
        mode = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
    except (ValueError, OSError, AttributeError):
        return False
    return name == "glibc" and (major, minor) >= (2, 35) and ("[madvise]" in mode or "[always]" in mode)


def reexec_with_hugepages() -> None:
    """Restart the current command with glibc's malloc backing large blocks with huge
    pages (``GLIBC_TUNABLES=glibc.malloc.hugetlb=1``), once, when available. The network's
    full-resolution buffers are allocated anew for every image; with 4 KiB pages the page
    faults cost up to a third of the forward pass (docs/benchmarks.md, *Extraction*). The setting is
    read by the dynamic loader, so it needs a new process; ``PLLOC_HUGEPAGES=0`` opts out."""
    if os.environ.get("PLLOC_HUGEPAGES", "1") == "0" or "glibc.malloc.hugetlb" in os.environ.get(
        "GLIBC_TUNABLES", ""
    ):
        return
    if not hugepages_available() or not getattr(sys, "orig_argv", None):
        return
    env = dict(os.environ)
    env["GLIBC_TUNABLES"] = ":".join(t for t in (env.get("GLIBC_TUNABLES"), "glibc.malloc.hugetlb=1") if t)
    env["PLLOC_HUGEPAGES"] = "0"  # never loop
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
    except OSError as e:  # keep going without
        logger.debug("No re-exec with huge pages: %s", e)


def numba_cache_is_warm(dispatcher) -> bool:
    """Whether numba's cache holds compiled code of this numba function (its cache folder is
    specific to the installed source file, so another install's cache does not count)."""
    try:
        folder = Path(dispatcher._cache._cache_path)
        name = dispatcher.py_func.__qualname__
    except AttributeError:
        return True  # no cache information: say nothing
    return folder.is_dir() and any(folder.glob(f"*{name}-*.nbi"))


def set_threads(n: int | None) -> None:
    """Use ``n`` CPU threads in torch, numba and OpenCV (None: leave the defaults)."""
    if n is None:
        return
    if n < 1:
        raise ValueError(f"--threads must be >= 1, got {n}.")
    import cv2
    import numba
    import torch

    torch.set_num_threads(n)
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    cv2.setNumThreads(n)


class HeapTrimmer:
    """Hands the allocator's free memory back to the OS every ``every`` calls of ``step``
    (glibc's ``malloc_trim``; nothing elsewhere). A loop that runs the network (large
    buffers allocated and freed for every image) and writes or reads h5 files (small
    allocations that stay) fragments glibc's heap, and the freed space between the small
    blocks is never returned: the resident size of ``plloc extract`` grew about 3.5 MB per
    640 x 480 image (4.9 GB of huge pages after the 2000 frames of the Stairs-size run) and
    stays flat with a trim every 16 images, at no measurable cost in time (docs/benchmarks.md, *Scale*)."""

    def __init__(self, every: int):
        self.every, self.calls, self.trim = max(1, int(every)), 0, _malloc_trim()

    def step(self) -> None:
        self.calls += 1
        if self.calls % self.every == 0 and self.trim:
            self.trim(0)


@functools.cache
def _malloc_trim():
    """glibc's ``malloc_trim`` through ctypes, or False (another C library or OS)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        fn = libc.malloc_trim
        fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
        return fn
    except (OSError, AttributeError):
        return False


_STAGES: list[dict] = []
_STAGE_FILE: list[Path] = []  # where the log is rewritten after each stage (a killed run keeps it)


def peak_rss_mb() -> float | None:
    """This process's peak resident memory so far (MB; None where the OS does not say)."""
    try:
        import resource
    except ImportError:  # not on Windows
        return None
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024 / (1024 if sys.platform == "darwin" else 1)  # bytes on macOS


def record_stage(name: str, seconds: float, count: int | None = None) -> None:
    """Add a stage's wall time (and how many items it processed) to the stage log, with the
    process's peak memory at its end."""
    _STAGES.append(
        {"stage": name, "seconds": round(seconds, 3), "count": count, "peak_rss_mb": peak_rss_mb()}
    )
    if _STAGE_FILE:
        write_stage_log(_STAGE_FILE[0], _STAGES)


@contextmanager
def stage(name: str, count: int | None = None):
    """``with stage("match", len(pairs)):`` times a block into the stage log."""
    t = time.perf_counter()
    try:
        yield
    finally:
        record_stage(name, time.perf_counter() - t, count)


def stage_log(clear: bool = False, file: str | Path | None = None) -> list[dict]:
    """The stages recorded so far in this process (oldest first). ``clear``: start a new
    log (and stop writing the old one's file); ``file``: from now on, rewrite the log to
    this JSON file after each stage (a killed run keeps the stages it finished)."""
    out = [dict(s) for s in _STAGES]
    if clear:
        _STAGES.clear()
        _STAGE_FILE.clear()
    if file is not None:
        _STAGE_FILE[:] = [Path(file)]
    return out


def format_stages(stages: list[dict]) -> str:
    """The stage log as a table: seconds, items, seconds per item, peak memory."""
    rows = [f"{'stage':<28}{'seconds':>9}{'items':>8}{'s/item':>9}{'peak RSS MB':>13}"]
    for s in stages:
        n = s.get("count")
        per = f"{s['seconds'] / n:.3f}" if n else "-"
        mem = f"{s['peak_rss_mb']:.0f}" if s.get("peak_rss_mb") is not None else "-"
        rows.append(f"{s['stage']:<28}{s['seconds']:>9.1f}{n if n is not None else '-':>8}{per:>9}{mem:>13}")
    return "\n".join(rows)


def write_stage_log(path: str | Path, stages: list[dict]) -> Path:
    """The stage log as JSON (written to a temporary file, then renamed)."""
    import json

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(stages, indent=1) + "\n")
    os.replace(tmp, path)
    return path
