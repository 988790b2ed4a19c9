"""Download Microsoft 7-Scenes (RGB-D frames with GT poses) for `plloc localize`.

    python datasets/download_7scenes.py --root datasets/7scenes [--scenes stairs chess ...]

Fetches ``<scene>.zip`` from ``--base-url`` (default: Microsoft's download server),
resuming partial downloads, unpacks it and its inner ``seq-XX.zip`` archives into
``<root>/<scene>/seq-XX/`` next to ``TrainSplit.txt`` / ``TestSplit.txt`` (the layout
``plloc/datasets/sevenscenes.py`` reads). About 1-3 GB per scene. Not run by the tests.

``--hloc-gt`` also fetches the files of the published protocol that hloc and LIMAP use
(courtesy of Torsten Sattler, on Google Drive, as hloc's 7-Scenes README gives them):
``7scenes_sfm_triangulated/<scene>/triangulated`` (SfM pseudo ground truth, COLMAP, with
``list_test.txt``) and ``7scenes_densevlad_retrieval_top_10/<scene>_top10.txt``. Then:

    plloc localize --scene stairs --root datasets/7scenes \
        --reference datasets/7scenes/7scenes_sfm_triangulated/stairs/triangulated \
        --retrieval datasets/7scenes/7scenes_densevlad_retrieval_top_10/stairs_top10.txt
"""

from __future__ import annotations

import argparse
import zipfile
from pathlib import Path

from plloc.datasets.download import fetch_and_extract
from plloc.datasets.sevenscenes import SCENES

BASE_URL = "https://download.microsoft.com/download/2/8/5/28564B23-0828-408F-8631-23B1EFF1DAC8"
# Google Drive file ids of hloc's 7-Scenes README
HLOC_GT = {
    "7scenes_sfm_triangulated.zip": "1cu6KUR7WHO7G4EO49Qi3HEKU6n_yYDjb",
    "7scenes_densevlad_retrieval_top_10.zip": "1IbS2vLmxr1N0f3CEnd_wsYlgclwTyvB1",
}


def gdrive_url(file_id: str) -> str:
    """Direct download address of a public Google Drive file (no virus-scan page)."""
    return f"https://drive.usercontent.google.com/download?id={file_id}&export=download&confirm=t"


def download_hloc_gt(root: Path, keep_archives: bool = False) -> None:
    for name, file_id in HLOC_GT.items():
        fetch_and_extract(
            gdrive_url(file_id), root / "archives" / name, root, root / f".{name}.done", keep_archives
        )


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
    ap.add_argument("--hloc-gt", action="store_true", help="also the published protocol's SfM GT and pairs")
    args = ap.parse_args()
    download(args.root, args.scenes, args.base_url, args.keep_archives)
    if args.hloc_gt:
        download_hloc_gt(args.root, args.keep_archives)
    print(f"7-Scenes in {args.root}; run: plloc localize --scene {args.scenes[0]} --root {args.root} -o out")


if __name__ == "__main__":
    main()
