"""Resumable downloads with a progress bar and archive extraction (for ``datasets/``).

``fetch(url, dest)`` streams into ``dest.part`` (resuming a partial file with an HTTP
Range request when the server allows it) and renames it when complete; ``extract``
unpacks zip/tar archives with the standard library and ``.7z`` archives with the ``7z``
tool (p7zip) when it is on PATH; ``fetch_and_extract`` does both once per archive, behind a
marker file, so a killed run resumes where it stopped. Nothing here runs in the test suite against the
network: tests use ``file://`` URLs.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import urllib.request
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm


def fetch(url: str, dest: str | Path, chunk: int = 1 << 20) -> Path:
    """Download ``url`` to ``dest`` (skipped when ``dest`` exists)."""
    dest = Path(dest)
    if dest.is_file():
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    start = part.stat().st_size if part.is_file() else 0
    req = urllib.request.Request(url, headers={"Range": f"bytes={start}-"} if start else {})
    try:
        resp = urllib.request.urlopen(req, timeout=60)  # noqa: S310 - URLs come from the scripts
    except OSError as e:
        raise ConnectionError(f"Cannot download {url}: {e}. Check the URL and your network.") from None
    with resp:
        status = getattr(resp, "status", None)
        if start and status != 206:  # no range support: restart
            start = 0
        total = resp.headers.get("Content-Length")
        total = int(total) + start if total else None
        with (
            open(part, "ab" if start else "wb") as f,
            tqdm(total=total, initial=start, unit="B", unit_scale=True, desc=dest.name) as bar,
        ):
            while True:
                buf = resp.read(chunk)
                if not buf:
                    break
                f.write(buf)
                bar.update(len(buf))
    os.replace(part, dest)
    return dest


def extract(archive: str | Path, dest: str | Path) -> Path:
    """Unpack an archive into ``dest`` (zip, tar.*, or 7z with the ``7z`` tool)."""
    archive, dest = Path(archive), Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    if archive.suffix == ".7z":
        tool = shutil.which("7z") or shutil.which("7za")
        if tool is None:
            raise RuntimeError(
                f"{archive.name} is a 7z archive and no 7z tool is on PATH: install p7zip "
                "(apt-get install p7zip-full) and rerun."
            )
        subprocess.run([tool, "x", "-y", f"-o{dest}", str(archive)], check=True, stdout=subprocess.DEVNULL)
    else:
        shutil.unpack_archive(str(archive), str(dest))
    return dest


def fetch_and_extract(
    url: str,
    archive: str | Path,
    dest: str | Path,
    marker: str | Path,
    keep_archive: bool = False,
    after: Callable[[], None] | None = None,
) -> bool:
    """Download ``url`` to ``archive`` and unpack it into ``dest``, unless ``marker``
    exists; ``after`` runs once the archive is unpacked (e.g. inner archives), then the
    marker is written and the archive removed (unless ``keep_archive``). Returns whether
    anything was done."""
    marker = Path(marker)
    if marker.is_file():
        return False
    arc = fetch(url, archive)
    extract(arc, dest)
    if after is not None:
        after()
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text("ok\n")
    if not keep_archive:
        arc.unlink()
    return True
