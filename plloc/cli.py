"""The ``plloc`` command line. Defaults come from the library's config dataclasses."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from . import __version__
from .extractor import ExtractorConfig

logger = logging.getLogger("plloc")


def _cmd_extract(args: argparse.Namespace) -> int:
    from . import extract
    from .extractor import load_model

    model = load_model(
        args.weights,
        device=args.device,
        max_keypoints=args.max_keypoints,
        max_lines=args.max_lines,
        resize=args.resize,
        precision=args.precision,
    )
    weights_id = "embedded" if args.weights is None else Path(args.weights).name
    out = extract.run(model, args.image_dir, args.output, overwrite=args.overwrite, weights_id=weights_id)
    print(f"Features written to {out}")
    return 0


def _cmd_sample(args: argparse.Namespace) -> int:
    import cv2

    from .sample import sample_image

    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(sample_image(seed=args.seed), cv2.COLOR_RGB2BGR))
    print(f"Sample image written to {out}")
    return 0


def _cmd_lines(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from .image import read_image
    from .lines import detect_lines

    image = read_image(args.image)
    lines, scores = detect_lines(image, min_length=args.min_length)
    print(f"{len(lines)} line segments")
    if args.output:
        canvas = cv2.cvtColor(
            image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2RGB), cv2.COLOR_RGB2BGR
        )
        canvas = (canvas // 2).astype(np.uint8) if canvas.dtype == np.uint8 else canvas
        for seg in lines - 0.5:  # COLMAP -> OpenCV drawing coordinates
            a, b = (tuple(int(round(v)) for v in p) for p in seg)
            cv2.line(canvas, a, b, (0, 255, 0), 1, cv2.LINE_AA)
        cv2.imwrite(args.output, canvas)
        print(f"Drawing written to {args.output}")
    return 0


def _cmd_match(args: argparse.Namespace) -> int:
    from . import match
    from .pairs import exhaustive_pairs, read_pairs

    if (args.pairs is None) == (not args.exhaustive):
        raise ValueError("Give exactly one of --pairs FILE or --exhaustive.")
    if args.exhaustive:
        import h5py

        from .io import list_images

        if not Path(args.features).is_file():
            raise FileNotFoundError(f"Features file not found: {args.features}. Run `plloc extract` first.")
        with h5py.File(args.features, "r") as h5:
            pairs = exhaustive_pairs(list_images(h5))
    else:
        pairs = read_pairs(args.pairs)
    lines = {"method": args.line_method}
    conf = match.MatchConfig.from_dict({"ratio": args.ratio, "guided": args.guided, "lines": lines})
    out = match.run(args.features, pairs, args.output, conf, overwrite=args.overwrite)
    print(f"{len(pairs)} pairs matched into {out}")
    return 0


def _cmd_pairs(args: argparse.Namespace) -> int:
    from .pairs import exhaustive_pairs, pose_pairs, write_pairs

    if args.model:
        import pycolmap

        if not Path(args.model).is_dir():
            raise FileNotFoundError(f"COLMAP model folder not found: {args.model}.")
        rec = pycolmap.Reconstruction(args.model)
        poses = {im.name: im.cam_from_world().matrix() for im in rec.images.values()}
        pairs = pose_pairs(poses, args.num_neighbors, args.max_angle)
    else:
        from .extract import list_image_files

        pairs = exhaustive_pairs(list_image_files(args.image_dir))
    write_pairs(args.output, pairs)
    print(f"{len(pairs)} pairs written to {args.output}")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    import numpy as np

    from .image import read_image
    from .io import read_features, read_matches
    from .viz import draw_features, draw_matches, save_png

    root = Path(args.image_dir)
    if len(args.names) == 1:
        name = args.names[0]
        canvas = draw_features(read_image(root / name), read_features(args.features, name))
    elif len(args.names) == 2:
        if not args.matches:
            raise ValueError("Showing a pair needs --matches matches.h5.")
        a, b = args.names
        H = None
        if args.homography:
            from .evaluation import load_oxford_homography

            H = load_oxford_homography(args.homography)
        canvas = draw_matches(
            read_image(root / a),
            read_image(root / b),
            read_features(args.features, a),
            read_features(args.features, b),
            read_matches(args.matches, a, b),
            H=None if H is None else np.asarray(H),
        )
    else:
        raise ValueError("Give one image name (features) or two (matches).")
    print(f"Picture written to {save_png(args.output, canvas)}")
    return 0


def _cmd_triangulate(args: argparse.Namespace) -> int:
    from .extractor import load_model
    from .mapping.triangulation import triangulate_scene

    if args.dataset:
        from .datasets import eth3d

        if args.dataset != "eth3d" or not args.scene:
            raise ValueError("--dataset supports 'eth3d' with --scene NAME.")
        images, reference = eth3d.scene_paths(args.root, args.scene)
    else:
        if not (args.images and args.reference):
            raise ValueError(
                "Give --images DIR and --reference SPARSE_DIR (or --dataset eth3d --scene NAME)."
            )
        images, reference = args.images, args.reference
    from .mapping.colmap import check_image_names, read_reference

    check_image_names(read_reference(reference), images)  # input errors before loading the model
    model = load_model(args.weights, max_keypoints=args.max_keypoints, resize=args.resize)
    res = triangulate_scene(
        images,
        reference,
        args.output,
        model=model,
        num_neighbors=args.num_neighbors,
        lines=not args.no_lines,
        guided=args.guided,
    )
    _print_mapping(res)
    return 0


def _print_mapping(res) -> None:
    for k, v in res.summary().items():
        print(f"{k:>32}: {v:.3f}" if isinstance(v, float) else f"{k:>32}: {v}")
    print(f"Model written to {res.model_dir}")
    for k, v in res.outputs.items():
        print(f"{k:>32}: {v}")


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    from .extractor import load_model
    from .mapping.reconstruction import reconstruct

    params = None
    if args.camera_params:
        try:
            params = [float(v) for v in args.camera_params.split(",")]
        except ValueError:
            raise ValueError(
                f"--camera-params must be comma-separated numbers, got {args.camera_params!r}."
            ) from None
    model = load_model(args.weights, max_keypoints=args.max_keypoints, resize=args.resize)
    res = reconstruct(
        args.images,
        args.output,
        model=model,
        mapper=args.mapper,
        camera_mode=args.camera_mode,
        camera_model=args.camera_model,
        camera_params=params,
        lines=not args.no_lines,
    )
    _print_mapping(res)
    return 0


def _read_intrinsics(path) -> dict[str, dict]:
    """hloc-style query list: ``name MODEL WIDTH HEIGHT params...`` per line."""
    out = {}
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"Intrinsics file not found: {p}.")
    for k, line in enumerate(p.read_text().splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) < 5:
            raise ValueError(f"{p}:{k}: expected 'name MODEL WIDTH HEIGHT params...', got {line!r}.")
        try:
            out[parts[0]] = {
                "model": parts[1],
                "width": int(parts[2]),
                "height": int(parts[3]),
                "params": [float(v) for v in parts[4:]],
            }
        except ValueError:
            raise ValueError(f"{p}:{k}: width, height and params must be numbers: {line!r}.") from None
    return out


def _print_table(table: dict) -> None:
    keys = ["queries", "failed", "median_cm", "median_deg", "recall_5cm_5deg", "recall_2cm_2deg"]
    print(f"{'':<14}" + "".join(f"{k:>16}" for k in keys))
    for label, row in table.items():
        cells = "".join(f"{row[k]:>16.3f}" if isinstance(row[k], float) else f"{row[k]:>16}" for k in keys)
        print(f"{label:<14}{cells}")


def _cmd_localize(args: argparse.Namespace) -> int:
    from .extractor import load_model

    if args.scene:
        from .datasets import localize_7scenes
        from .datasets.sevenscenes import scene_dir

        scene_dir(args.root, args.scene)  # clear message with the download command when absent
        model = load_model(args.weights, max_keypoints=args.max_keypoints, resize=args.resize)

        table = localize_7scenes.run(
            args.root,
            args.scene,
            args.output,
            model,
            lines=not args.no_lines,
            num_retrieved=args.num_retrieved,
            depth_dir=args.depth,
        )
        _print_table(table)
        print(f"Poses written to {args.output}")
        return 0
    if not (args.map and args.queries and args.intrinsics):
        raise ValueError("Give --scene NAME (7-Scenes), or --map DIR --queries DIR --intrinsics FILE.")
    from .localization import LocalizationMap, localize, write_results
    from .pairs import read_pairs

    cams = _read_intrinsics(args.intrinsics)
    qdir = Path(args.queries)
    missing = [n for n in cams if not (qdir / n).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{len(missing)} query image(s) of {args.intrinsics} not in {qdir}: {missing[:5]}"
        )
    retrieval = None
    if args.retrieval:
        retrieval = {}
        for a, b in read_pairs(args.retrieval):
            retrieval.setdefault(a, []).append(b)
    lmap = LocalizationMap.load(args.map)
    model = load_model(args.weights, max_keypoints=args.max_keypoints, resize=args.resize)
    res = localize(
        model,
        lmap,
        {n: qdir / n for n in cams},
        cams,
        retrieval=retrieval,
        num_retrieved=args.num_retrieved,
        use_lines=not args.no_lines,
    )
    out = write_results(args.output, res)
    ok = sum(r.ok for r in res.values())
    print(f"{ok}/{len(res)} queries localized; poses in {out}, status in {out}.status")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    run_demo(args.output, weights=args.weights)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from .train.trainer import TrainConfig, train

    conf = TrainConfig.from_file(args.config, steps=args.steps, device=args.device, out=args.out)
    last = train(conf, max_minutes=args.max_minutes)
    print(f"Checkpoint written to {last} (rerun the same command to resume)")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .train.trainer import export_weights

    out = export_weights(args.checkpoint, args.output)
    print(f"Weights written to {out} (fp16, checksum in {out.parent / 'SHA256SUMS'})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    d = ExtractorConfig()
    parser = argparse.ArgumentParser(
        prog="plloc", description="Point-line local features, mapping and localization."
    )
    parser.add_argument("--version", action="version", version=f"plloc {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("extract", help="extract points and lines of every image in a folder")
    p.add_argument("image_dir", help="folder of images (searched recursively)")
    p.add_argument("-o", "--output", required=True, help="features.h5 to write")
    p.add_argument(
        "--weights", default=None, help="plloc checkpoint, upal.tar or ALIKED .pth (default: embedded)"
    )
    p.add_argument("--max-keypoints", type=int, default=d.max_keypoints)
    p.add_argument("--max-lines", type=int, default=d.max_lines)
    p.add_argument(
        "--resize", type=int, default=d.resize, help="max image side for the network (default: full size)"
    )
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--precision", default=d.precision, choices=["auto", "fp32", "bf16"])
    p.add_argument("--overwrite", action="store_true", help="recompute images already in the output")
    p.set_defaults(func=_cmd_extract)

    p = sub.add_parser("lines", help="detect line segments of one image (classical LSD)")
    p.add_argument("image")
    p.add_argument("-o", "--output", default=None, help="PNG drawing of the segments")
    p.add_argument("--min-length", type=float, default=0.0)
    p.set_defaults(func=_cmd_lines)

    p = sub.add_parser("pairs", help="write a pairs file (exhaustive, or from the poses of a COLMAP model)")
    p.add_argument("-o", "--output", required=True, help="pairs.txt to write ('name0 name1' per line)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--image-dir", help="exhaustive pairs of the images in this folder")
    g.add_argument("--model", help="COLMAP model folder with known poses (covisibility by viewing direction)")
    p.add_argument("--num-neighbors", type=int, default=10, help="with --model: nearest cameras per image")
    p.add_argument(
        "--max-angle", type=float, default=60.0, help="with --model: max viewing-angle difference (deg)"
    )
    p.set_defaults(func=_cmd_pairs)

    p = sub.add_parser("match", help="match points and lines of image pairs (features.h5 -> matches.h5)")
    p.add_argument("features", help="features.h5 from `plloc extract`")
    p.add_argument("--pairs", default=None, help="pairs file, 'name0 name1' per line")
    p.add_argument("--exhaustive", action="store_true", help="match every pair of images in features.h5")
    p.add_argument("-o", "--output", required=True, help="matches.h5 to write")
    p.add_argument("--ratio", type=float, default=None, help="point ratio test (default: plain mutual NN)")
    p.add_argument("--line-method", default="sinkhorn", choices=["sinkhorn", "nn"])
    p.add_argument(
        "--guided", action="store_true", help="restrict line matches to the point matches' geometry"
    )
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=_cmd_match)

    p = sub.add_parser("show", help="draw one image's features or a pair's matches to PNG")
    p.add_argument("names", nargs="+", help="image name(s) as stored in features.h5")
    p.add_argument("--image-dir", required=True, help="folder the names are relative to")
    p.add_argument("--features", required=True)
    p.add_argument("--matches", default=None)
    p.add_argument(
        "--homography", default=None, help="GT homography file (Oxford, integer-centre) to colour matches"
    )
    p.add_argument("-o", "--output", required=True, help="PNG to write")
    p.set_defaults(func=_cmd_show)

    p = sub.add_parser("triangulate", help="triangulate points and lift 3D lines with known poses (COLMAP)")
    p.add_argument("--images", default=None, help="image folder (names as in the reference model)")
    p.add_argument("--reference", default=None, help="COLMAP model (text or binary) with the known poses")
    p.add_argument("--dataset", default=None, help="eth3d: read --scene from --root instead")
    p.add_argument("--scene", default=None)
    p.add_argument("--root", default="datasets/eth3d")
    p.add_argument("-o", "--output", required=True, help="output folder (caches, model/, lines.obj, ...)")
    p.add_argument("--weights", default=None, help="default: the embedded model")
    p.add_argument("--max-keypoints", type=int, default=2048)
    p.add_argument("--resize", type=int, default=None)
    p.add_argument("--num-neighbors", type=int, default=10)
    p.add_argument("--no-lines", action="store_true", help="points only")
    p.add_argument(
        "--guided",
        action="store_true",
        help="pose-guided point matching (within 4 px Sampson distance): more points, less accurate",
    )
    p.set_defaults(func=_cmd_triangulate)

    p = sub.add_parser("reconstruct", help="structure-from-motion with unknown poses (COLMAP) + 3D lines")
    p.add_argument("--images", required=True, help="image folder (searched recursively)")
    p.add_argument("-o", "--output", required=True, help="output folder (caches, model/, lines.obj, ...)")
    p.add_argument("--weights", default=None, help="default: the embedded model")
    p.add_argument("--max-keypoints", type=int, default=2048)
    p.add_argument("--resize", type=int, default=None)
    p.add_argument("--mapper", default="incremental", choices=["incremental", "global"])
    p.add_argument(
        "--camera-mode", default="per_folder", choices=["auto", "single", "per_folder", "per_image"]
    )
    p.add_argument("--camera-model", default="SIMPLE_RADIAL", help="COLMAP camera model")
    p.add_argument(
        "--camera-params", default=None, help="known intrinsics, e.g. 525,525,320,240 (kept fixed)"
    )
    p.add_argument("--no-lines", action="store_true")
    p.set_defaults(func=_cmd_reconstruct)

    p = sub.add_parser("localize", help="point+line visual localization (7-Scenes or your own queries)")
    p.add_argument(
        "--scene", default=None, help="7-Scenes scene (e.g. stairs): map from TrainSplit, query TestSplit"
    )
    p.add_argument("--root", default="datasets/7scenes")
    p.add_argument("--map", default=None, help="map folder written by `plloc triangulate`")
    p.add_argument("--queries", default=None, help="query image folder (with --map)")
    p.add_argument("--intrinsics", default=None, help="'name MODEL W H params...' per query (with --map)")
    p.add_argument("--retrieval", default=None, help="pairs file 'query db_image' (default: plloc VLAD)")
    p.add_argument("--num-retrieved", type=int, default=10)
    p.add_argument("--no-lines", action="store_true", help="points only")
    p.add_argument(
        "--depth",
        default=None,
        help="with --scene: folder of depth maps registered to the colour images "
        "(seq-XX/frame-XXXXXX.depth.png, mm) to depth-correct the map points",
    )
    p.add_argument(
        "--resize",
        type=int,
        default=None,
        help="network input long side for the queries (with --scene: also the map); "
        "default full resolution. 1024 on 1536 x 1024 queries: 2 s instead of 3 s per query",
    )
    p.add_argument("--weights", default=None, help="default: the embedded model")
    p.add_argument("--max-keypoints", type=int, default=2048)
    p.add_argument("-o", "--output", required=True, help="output folder (--scene) or poses.txt (--map)")
    p.set_defaults(func=_cmd_localize)

    p = sub.add_parser("demo", help="synthetic scene -> point+line map -> localization table (no download)")
    p.add_argument("-o", "--output", default="plloc_demo")
    p.add_argument("--weights", default=None, help="default: the embedded model")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("train", help="distil the UPAL network (resumes from <out>/last.pt)")
    p.add_argument("config", help="JSON training config (see pipelines/train/cpu.json)")
    p.add_argument("--steps", type=int, default=None, help="override the config's total steps")
    p.add_argument("--out", default=None, help="override the config's output folder")
    p.add_argument("--device", default=None, help="override the config's device (auto | cpu | cuda)")
    p.add_argument("--max-minutes", type=float, default=None, help="stop (and checkpoint) after this long")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("export", help="write a training checkpoint as shippable fp16 weights")
    p.add_argument("checkpoint")
    p.add_argument("-o", "--output", required=True)
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("sample", help="write a generated sample image (no download)")
    p.add_argument("-o", "--output", default="plloc_sample.png")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_sample)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="[plloc %(levelname)s] %(message)s"
    )
    try:
        return args.func(args)
    except (FileNotFoundError, ValueError, KeyError, RuntimeError, ConnectionError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"plloc {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("Interrupted; rerun the same command to resume.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
