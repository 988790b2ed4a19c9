"""Download the ETH3D high-resolution multi-view training scenes (undistorted DSLR images,
calibration and the laser-scan evaluation data).

    python datasets/download_eth3d.py --root datasets/eth3d [--scenes courtyard facade ...]

Per scene it fetches ``<scene>_dslr_undistorted.7z`` and ``<scene>_dslr_scan_eval.7z``
from ``--base-url`` (default https://www.eth3d.net/data), resuming partial downloads, and
unpacks them into ``<root>/<scene>/`` (needs the ``7z`` tool: apt-get install p7zip-full).
The layout plloc then reads is described in ``plloc/datasets/eth3d.py``; evaluate with
``plloc triangulate --dataset eth3d --scene NAME --root datasets/eth3d -o out/NAME``.
About 20 GB for all 13 scenes. Not run by the tests (they use a local fixture).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from plloc.datasets.download import fetch_and_extract
from plloc.datasets.eth3d import TRAINING_SCENES

BASE_URL = "https://www.eth3d.net/data"
PARTS = ("dslr_undistorted", "dslr_scan_eval")


def check_7z() -> None:
    """The archives are 7z: say so before downloading gigabytes that cannot be unpacked."""
    import shutil

    if not (shutil.which("7z") or shutil.which("7za")):
        raise SystemExit(
            "ETH3D's archives are .7z and no 7z tool is on PATH: install p7zip first "
            "(apt-get install p7zip-full, brew install p7zip), then rerun."
        )


def download(root: Path, scenes: list[str], base_url: str = BASE_URL, keep_archives: bool = False) -> None:
    unknown = sorted(set(scenes) - set(TRAINING_SCENES))
    if unknown:
        raise SystemExit(f"Unknown ETH3D training scene(s) {unknown}; choose from {TRAINING_SCENES}.")
    check_7z()
    for scene in scenes:
        for part in PARTS:
            name = f"{scene}_{part}.7z"
            fetch_and_extract(
                f"{base_url.rstrip('/')}/{name}",
                root / "archives" / name,
                root,
                root / scene / f".{part}.done",
                keep_archives,
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=Path("datasets/eth3d"))
    ap.add_argument("--scenes", nargs="+", default=TRAINING_SCENES)
    ap.add_argument("--base-url", default=BASE_URL)
    ap.add_argument("--keep-archives", action="store_true")
    args = ap.parse_args()
    download(args.root, args.scenes, args.base_url, args.keep_archives)
    print(f"ETH3D scenes in {args.root}")


if __name__ == "__main__":
    main()
