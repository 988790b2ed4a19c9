"""Download Microsoft 7-Scenes (RGB-D frames with GT poses) for `plloc localize`.

    python datasets/download_7scenes.py --root datasets/7scenes [--scenes stairs chess ...]

Fetches ``<scene>.zip`` from ``--base-url`` (default: Microsoft's download server),
resuming partial downloads, unpacks it and its inner ``seq-XX.zip`` archives into
``<root>/<scene>/seq-XX/`` next to ``TrainSplit.txt`` / ``TestSplit.txt`` (the layout
``plloc/datasets/sevenscenes.py`` reads). About 1-3 GB per scene. Not run by the tests.
"""

from __future__ import annotations

import argparse
import zipfile
from pathlib import Path

from plloc.datasets.download import fetch_and_extract
from plloc.datasets.sevenscenes import SCENES

BASE_URL = "https://download.microsoft.com/download/2/8/5/28564B23-0828-408F-8631-23B1EFF1DAC8"


def download(root: Path, scenes: list[str], base_url: str = BASE_URL, keep_archives: bool = False) -> None:
    unknown = sorted(set(scenes) - set(SCENES))
    if unknown:
        raise SystemExit(f"Unknown 7-Scenes scene(s) {unknown}; choose from {SCENES}.")
    for scene in scenes:

        def unpack_sequences(scene_dir: Path = root / scene) -> None:
            for inner in sorted(scene_dir.glob("seq-*.zip")):
                with zipfile.ZipFile(inner) as zf:
                    zf.extractall(scene_dir)
                inner.unlink()

        fetch_and_extract(
            f"{base_url.rstrip('/')}/{scene}.zip",
            root / "archives" / f"{scene}.zip",
            root,
            root / scene / ".done",
            keep_archives,
            after=unpack_sequences,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=Path("datasets/7scenes"))
    ap.add_argument("--scenes", nargs="+", default=["stairs"])
    ap.add_argument("--base-url", default=BASE_URL)
    ap.add_argument("--keep-archives", action="store_true")
    args = ap.parse_args()
    download(args.root, args.scenes, args.base_url, args.keep_archives)
    print(f"7-Scenes in {args.root}; run: plloc localize --scene {args.scenes[0]} --root {args.root} -o out")


if __name__ == "__main__":
    main()
