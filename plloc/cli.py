"""The ``plloc`` command line. Flags, defaults and help come from the library's option
dataclasses (``plloc.config.add_arguments``), so the CLI and the library agree."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from . import __version__
from .config import add_arguments, from_arguments
from .runtime import Terminated

logger = logging.getLogger("plloc")


def _configs():
    from .extractor import ExtractorConfig
    from .localization import LocalizationConfig
    from .mapping.reconstruction import ReconstructionConfig
    from .mapping.triangulation import TriangulationConfig
    from .match import MatchConfig
    from .matching import LineMatchConfig

    return (
        ExtractorConfig,
        MatchConfig,
        LineMatchConfig,
        TriangulationConfig,
        ReconstructionConfig,
        LocalizationConfig,
    )


def _load_model(args: argparse.Namespace):
    from .extractor import ExtractorConfig, load_model
    from .runtime import set_threads

    set_threads(args.threads)
    conf = from_arguments(ExtractorConfig, args)
    return load_model(args.weights, device=args.device, **conf.to_dict())


def _match_config(args: argparse.Namespace, exclude: tuple[str, ...] = ()):
    from .match import MatchConfig
    from .matching import LineMatchConfig

    drop = {k: MatchConfig.__dataclass_fields__[k].default for k in exclude}
    return from_arguments(MatchConfig, args, lines=from_arguments(LineMatchConfig, args), **drop)


def _pool(args: argparse.Namespace):
    """A Ray pool for --workers / --cluster, else a no-op context."""
    import contextlib

    if args.workers is None and args.cluster is None:
        return contextlib.nullcontext(None)
    from .distributed import RayPool

    return RayPool(workers=args.workers, cluster=args.cluster, threads=args.threads)


def _cmd_extract(args: argparse.Namespace) -> int:
    from . import extract

    model = _load_model(args)
    stats: dict = {}
    with _pool(args) as pool:
        out = extract.run(
            model,
            args.image_dir,
            args.output,
            overwrite=args.overwrite,
            pool=pool,
            cache=args.cache,
            stats=stats,
        )
    print(
        f"Features written to {out} ({stats.get('extracted', 0)} images extracted, "
        f"{stats.get('cached', 0)} from the feature cache, {stats.get('done', 0)} already there)"
    )
    return 0


def _cmd_sample(args: argparse.Namespace) -> int:
    import cv2

    from .sample import sample_image

    out = Path(args.output)
    if out.is_dir() or not cv2.haveImageWriter(str(out)):
        raise ValueError(f"Cannot write an image to {out}: give a file name with an image extension (.png).")
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(sample_image(seed=args.seed), cv2.COLOR_RGB2BGR)):
        raise ValueError(f"Cannot write {out}: use an image extension (.png) in a writable folder.")
    print(f"Sample image written to {out}")
    return 0


def _cmd_lines(args: argparse.Namespace) -> int:
    import numpy as np

    from .image import read_image
    from .lines import detect_lines
    from .types import Features
    from .viz import draw_features, save_png

    image = read_image(args.image)
    lines, scores = detect_lines(image, min_length=args.min_length)
    print(f"{len(lines)} line segments")
    if args.output:
        f = Features.empty((image.shape[1], image.shape[0]))
        f.lines, f.line_scores = lines.astype(np.float32), scores.astype(np.float32)
        print(
            f"Drawing written to {save_png(args.output, draw_features(image, f, name=Path(args.image).name))}"
        )
    return 0


def _cmd_match(args: argparse.Namespace) -> int:
    from . import match
    from .io import FeatureFile
    from .pairs import exhaustive_pairs, read_pairs

    if (args.pairs is None) == (not args.exhaustive):
        raise ValueError("Give exactly one of --pairs FILE or --exhaustive.")
    if args.exhaustive:
        with FeatureFile(args.features) as ff:
            pairs = exhaustive_pairs(ff.names)
    else:
        pairs = read_pairs(args.pairs)
    pairs = match.unique_pairs(pairs)  # a pair and its reverse are one pair
    if not pairs:
        logging.getLogger(__name__).warning(
            "%s gives no pairs to match: the matches file will be empty.", args.pairs or args.features
        )
    from .runtime import set_threads

    set_threads(args.threads)
    with _pool(args) as pool:
        out = match.run(
            args.features, pairs, args.output, _match_config(args), overwrite=args.overwrite, pool=pool
        )
    print(f"{len(pairs)} pairs matched into {out}")
    return 0


def _cmd_pairs(args: argparse.Namespace) -> int:
    from .pairs import exhaustive_pairs, pose_pairs, retrieval_pairs, sequential_pairs, write_pairs

    if args.features:
        from .io import FeatureFile

        if not (args.retrieval or args.sequential):
            raise ValueError("With --features give --retrieval N and/or --sequential K.")
        with FeatureFile(args.features) as ff:
            pairs = set()
            if args.retrieval:
                pairs |= set(retrieval_pairs({n: ff.read(n).descriptors for n in ff.names}, args.retrieval))
            if args.sequential:
                pairs |= set(sequential_pairs(ff.names, args.sequential))
        pairs = sorted(pairs)
    elif args.retrieval or args.sequential:
        raise ValueError("--retrieval / --sequential pair images by their features: give --features F.h5.")
    elif args.model:
        from .mapping.colmap import pose_matrix, read_reference

        rec = read_reference(args.model)
        poses = {im.name: pose_matrix(im) for im in rec.images.values()}
        pairs = pose_pairs(poses, args.num_neighbors, args.max_angle)
    else:
        from .extract import list_image_files

        pairs = exhaustive_pairs(list_image_files(args.image_dir))
    write_pairs(args.output, pairs)
    print(f"{len(pairs)} pairs written to {args.output}")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    from .extract import check_features_match_images
    from .image import read_image
    from .io import FeatureFile, MatchFile, StageMismatch, feature_counts
    from .viz import draw_features, draw_matches, save_png

    root = Path(args.image_dir)
    if len(args.names) not in (1, 2):
        raise ValueError("Give one image name (features) or two (matches).")
    if len(args.names) == 2 and not args.matches:
        raise ValueError("Showing a pair needs --matches matches.h5.")
    with FeatureFile(args.features) as ff:
        feats = [ff.read(n) for n in args.names]
        check_features_match_images(ff.entries, root, args.names, args.features, flag="--image-dir")
        digests = tuple(ff.digest(n) for n in args.names)
    images = [read_image(root / n) for n in args.names]
    for n, img, f in zip(args.names, images, feats, strict=True):  # features without a recorded image digest
        if tuple(f.image_size) != (img.shape[1], img.shape[0]):
            raise ValueError(
                f"{args.features} holds features of a {f.image_size[0]} x {f.image_size[1]} image {n!r}, "
                f"but {root / n} is {img.shape[1]} x {img.shape[0]}: give the --image-dir they were "
                "extracted from, or extract these images again."
            )
    if len(args.names) == 1:
        canvas = draw_features(images[0], feats[0], name=args.names[0])
    else:
        a, b = args.names
        H = None
        if args.homography:
            from .evaluation import load_oxford_homography

            H = load_oxford_homography(args.homography)
        with MatchFile(args.matches) as mf:  # refuses matches computed from other features
            try:
                m = mf.get(a, b, feature_counts(feats[0]), feature_counts(feats[1]), digests=digests)
            except StageMismatch:
                raise ValueError(
                    f"{args.matches}: the matches of ({a}, {b}) were computed from other features than "
                    f"{args.features}; pass the --features they were matched from, or match these features "
                    "again (`plloc match` with another -o, or --overwrite)."
                ) from None
        inliers, what = None, "inliers"
        if H is None:  # inliers and outliers of the pair's own epipolar geometry
            from .viz import epipolar_inliers

            inliers, what = epipolar_inliers(feats[0], feats[1], m)
            n = len(m.point_matches)
            print(
                f"{a} - {b}: {n} point matches, {int(inliers.sum())} {what} (green), "
                f"{n - int(inliers.sum())} outliers (red); {len(m.line_matches)} line matches"
            )
        else:
            from .evaluation import point_errors

            ok = point_errors(feats[0].keypoints, feats[1].keypoints, m.point_matches, H) <= 3.0
            print(
                f"{a} - {b}: {len(ok)} point matches, {int(ok.sum())} correct within 3 px of the "
                f"homography (green), {len(ok) - int(ok.sum())} wrong (red); "
                f"{len(m.line_matches)} line matches"
            )
        canvas = draw_matches(
            images[0],
            images[1],
            feats[0],
            feats[1],
            m,
            H=H,
            names=(a, b),
            point_inliers=inliers,
            inliers_what=what,
        )
    print(f"Picture written to {save_png(args.output, canvas)}")
    return 0


def _read_names(path) -> list[str]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"Image list not found: {p}.")
    from .io import read_text

    lines = read_text(p, "image list").splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")]


def _cmd_triangulate(args: argparse.Namespace) -> int:
    from .mapping.colmap import check_image_names, read_reference, subset_model
    from .mapping.triangulation import TriangulationConfig, triangulate_scene

    if args.dataset:
        from .datasets import eth3d

        if args.dataset != "eth3d" or not args.scene:
            raise ValueError("--dataset supports 'eth3d' with --scene NAME.")
        images, reference = eth3d.scene_paths(args.root, args.scene)
        output = args.output or f"outputs/eth3d/{args.scene}"
    else:
        if not (args.images and args.reference):
            raise ValueError(
                "Give --images DIR and --reference SPARSE_DIR (or --dataset eth3d --scene NAME)."
            )
        if not args.output:
            raise ValueError("Give -o OUTPUT (the map folder to write).")
        images, reference, output = args.images, args.reference, args.output
    names = _read_names(args.image_list) if args.image_list else None
    rec = read_reference(reference)
    check_image_names(
        rec if names is None else subset_model(rec, names, reference), images
    )  # before the model
    model = _load_model(args)
    _start_stage_log(output)
    res = triangulate_scene(
        images,
        reference,
        output,
        model=model,
        config=from_arguments(TriangulationConfig, args),
        match_config=_match_config(args, exclude=("guided",)),
        overwrite=args.overwrite,
        image_names=names,
        features=args.features,
        matches=args.matches,
        cache=args.cache,
    )
    _print_mapping(res, output)
    return 0


def _start_stage_log(output) -> None:
    """A new stage log, rewritten to OUTPUT/timings.json after each stage."""
    from .runtime import stage_log

    Path(output).mkdir(parents=True, exist_ok=True)
    stage_log(clear=True, file=Path(output) / "timings.json")


def _print_mapping(res, output) -> None:
    from .runtime import format_stages, stage_log

    for k, v in res.summary().items():
        print(f"{k:>32}: {v:.3f}" if isinstance(v, float) else f"{k:>32}: {v}")
    print(f"Model written to {res.model_dir}")
    for k, v in res.outputs.items():
        print(f"{k:>32}: {v}")
    stages = stage_log(clear=True)
    if stages:
        print(format_stages(stages))
        print(f"(stage times: {Path(output) / 'timings.json'})")


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    from .mapping.reconstruction import ReconstructionConfig, reconstruct

    params = None
    if args.camera_params:
        try:
            params = [float(v) for v in args.camera_params.split(",")]
        except ValueError:
            raise ValueError(
                f"--camera-params must be comma-separated numbers, got {args.camera_params!r}."
            ) from None
    conf = from_arguments(ReconstructionConfig, args, camera_params=params)
    model = _load_model(args)
    _start_stage_log(args.output)
    res = reconstruct(
        args.images, args.output, model=model, config=conf, overwrite=args.overwrite, cache=args.cache
    )
    _print_mapping(res, args.output)
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from .view import write_html

    out = write_html(args.map, args.output)
    print(f"Interactive map written to {out} (one self-contained file: open it in a browser, offline)")
    return 0


def read_intrinsics(path) -> dict[str, dict]:
    """hloc-style query list: ``name MODEL WIDTH HEIGHT params...`` per line, validated
    (known COLMAP model, the right number of parameters)."""
    from .pose import check_camera

    out = {}
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"Intrinsics file not found: {p}.")
    from .io import read_text

    for k, line in enumerate(read_text(p, "intrinsics file").splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) < 5:
            raise ValueError(f"{p}:{k}: expected 'name MODEL WIDTH HEIGHT params...', got {line!r}.")
        try:
            cam = {
                "model": parts[1],
                "width": int(parts[2]),
                "height": int(parts[3]),
                "params": [float(v) for v in parts[4:]],
            }
        except ValueError:
            raise ValueError(f"{p}:{k}: width, height and params must be numbers: {line!r}.") from None
        if parts[0] in out:
            raise ValueError(f"{p}:{k}: {parts[0]} is listed twice.")
        out[parts[0]] = check_camera(cam, where=f"{p}:{k}")
    if not out:
        raise ValueError(f"{p} lists no query.")
    return out


def _read_retrieval(path) -> dict[str, list[str]]:
    from .pairs import read_pairs

    out: dict[str, list[str]] = {}
    for a, b in read_pairs(path):
        out.setdefault(a, []).append(b)
    return out


def _cmd_localize(args: argparse.Namespace) -> int:
    from .localization import LocalizationConfig, format_table
    from .runtime import format_stages, stage_log

    conf = from_arguments(LocalizationConfig, args)
    if args.scene:
        from .datasets import localize_7scenes
        from .datasets.sevenscenes import scene_dir

        scene_dir(args.root, args.scene)  # clear message with the download command when absent
        output = args.output or f"outputs/7scenes/{args.scene}"
        model = _load_model(args)
        retrieval = _read_retrieval(args.retrieval) if args.retrieval else None
        table = localize_7scenes.run(
            args.root,
            args.scene,
            output,
            model,
            lines=conf.use_lines,
            depth_dir=args.depth,
            config=conf,
            overwrite=args.overwrite,
            reference=args.reference,
            retrieval=retrieval,
            adaptive_limit=args.adaptive_limit,
        )
        print(format_table(table))
        print(format_stages(stage_log(clear=True)))
        print(f"Poses written to {output} (stage times: timings.json)")
        return 0
    if not (args.map and args.queries and args.intrinsics):
        raise ValueError("Give --scene NAME (7-Scenes), or --map DIR --queries DIR --intrinsics FILE.")
    if not args.output:
        raise ValueError("Give -o poses.txt (the results file to write).")
    from .localization import LocalizationMap, write_results

    if args.depth:
        raise ValueError("--depth applies to --scene (7-Scenes depth maps); a --map was built without them.")
    cams = read_intrinsics(args.intrinsics)
    qdir = Path(args.queries)
    if not qdir.is_dir():
        raise FileNotFoundError(f"Query folder not found: {qdir}.")
    retrieval = None
    if args.retrieval:
        retrieval = _read_retrieval(args.retrieval)
        unknown = sorted(set(retrieval) - set(cams))
        if unknown:
            raise ValueError(
                f"{len(unknown)} query image(s) of {args.retrieval} have no intrinsics in {args.intrinsics}: "
                f"{unknown[:5]}. Add them to the intrinsics file."
            )
    lmap = LocalizationMap.load(args.map)
    model = _load_model(args)
    lmap.check_extractor(model)  # before any query: features of other weights do not match
    res = _localize_resumable(args, model, lmap, {n: qdir / n for n in cams}, cams, retrieval, conf)
    from .extract import list_image_files
    from .pose import PoseResult

    try:  # every image of the folder is a query: one without intrinsics fails, it is not dropped
        found = list_image_files(qdir)
    except ValueError:  # no image at all: the listed queries fail as not found
        found = []
    for n in sorted(set(found) - set(cams)):
        res[n] = PoseResult(
            "failed", f"no intrinsics in {args.intrinsics}: add a line '{n} MODEL WIDTH HEIGHT params...'"
        )
    out = write_results(args.output, res)
    _print_queries(res)
    ok = sum(r.ok for r in res.values())
    warned = sum(bool(r.ok and r.warning) for r in res.values())
    extra = f" ({warned} with an intrinsics warning)" if warned else ""
    print(f"{ok}/{len(res)} queries localized{extra}; poses in {out}, status in {out}.status")
    return 0


def _print_queries(res: dict) -> None:
    """One line per query: name, ok / failed, inliers, reprojection error, reason or warning."""
    for name in sorted(res):
        r = res[name]
        fig = r.intrinsics or {}
        err = fig.get("median_error")
        err = f", median error {err:.2f} px" if err is not None and err == err else ""
        inl = f"{r.num_point_inliers} point + {r.num_line_inliers} line inliers"
        if r.ok:
            print(f"  {name}: ok, {inl}{err}" + (f"; WARNING {r.warning}" if r.warning else ""))
        else:
            print(f"  {name}: failed ({inl}): {r.reason}")


def _localize_resumable(args, model, lmap, queries, cams, retrieval, conf) -> dict:
    """``localize`` with a journal next to the output (``<output>.queries.jsonl``): a killed
    run resumes; an entry is reused only for the same map, model, options, code, query image
    content, camera and retrieved images (``QueryJournal``)."""
    from dataclasses import asdict

    from .io import file_sha256
    from .journal import QueryJournal, localize_journaled, pose_code_identity

    out = Path(args.output)
    context = {
        "map": file_sha256(Path(args.map) / "map.json"),
        "model": model.describe(),
        "config": asdict(conf),
        "code": pose_code_identity(),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    journal = QueryJournal(out.with_name(out.name + ".queries.jsonl"), context, overwrite=args.overwrite)
    res, _ = localize_journaled(journal, model, lmap, queries, cams, {"": conf.use_lines}, retrieval, conf)
    return res[""]


def _cmd_convert(args: argparse.Namespace) -> int:
    from .interop import hloc

    if (args.to is None) == (args.from_ is None):
        raise ValueError("Give exactly one of --to hloc or --from hloc.")
    kind = _file_kind(args.input, hloc=args.from_ is not None)
    if args.to:
        if kind == "features":
            out = hloc.export_features(args.input, args.output, as_half=args.as_half)
        else:
            if not args.features:
                raise ValueError(
                    "Converting matches needs --features FEATURES.h5 (the file they were matched from)."
                )
            out = hloc.export_matches(args.input, args.features, args.output)
    elif kind == "features":
        out = hloc.import_features(args.input, args.output, lines_from=args.lines)
    else:
        if not (args.features and args.pairs):
            raise ValueError(
                "Importing hloc matches needs --features (the converted features) and --pairs PAIRS.txt."
            )
        from .pairs import read_pairs

        out = hloc.import_matches(
            args.input,
            args.features,
            read_pairs(args.pairs),
            args.output,
            line_matches_from=args.line_matches,
        )
    print(f"{kind.capitalize()} written to {out}")
    return 0


def _file_kind(path, hloc: bool) -> str:
    """'features' or 'matches' for a plloc or hloc h5 file (by its datasets)."""
    import h5py

    from .io import open_h5

    with open_h5(path) as h5:
        found = []

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                found.append(name.rsplit("/", 1)[-1])
                return len(found) > 50 or None

        h5.visititems(visit)
    names = set(found)
    if {"matches0"} & names or {"point_matches"} & names:
        return "matches"
    if "keypoints" in names:
        return "features"
    raise ValueError(
        f"{path} is neither a features nor a matches file ({'hloc' if hloc else 'plloc'} layout)."
    )


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo
    from .runtime import set_threads

    set_threads(args.threads)
    run_demo(args.output, weights=args.weights)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from .train.fast_df import FastDFConfig, is_fast_df_config, train_fast_df

    if is_fast_df_config(args.config):  # the fast model's distance-field head
        best = train_fast_df(FastDFConfig.from_file(args.config, steps=args.steps, out=args.out))
        print(f"Best checkpoint: {best} (rerun the same command to resume; export it with plloc export)")
        return 0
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


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows every default; a flag without a default (None, False) shows none."""

    def _get_help_string(self, action):
        switches = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._HelpAction)
        if isinstance(action, switches) or action.default is None or action.default is argparse.SUPPRESS:
            return action.help
        return super()._get_help_string(action)


def _model_flags(p: argparse.ArgumentParser) -> None:
    from .extractor import ExtractorConfig

    p.add_argument(
        "--weights",
        default=None,
        help="an embedded model: upal (the default: the paper's network) or fast (the same points, a "
        "distance-field head of 21x fewer multiply-adds); or a plloc checkpoint, upal.tar or an ALIKED .pth",
    )
    p.add_argument("--device", default="auto", help="auto (CUDA when available) | cpu | cuda")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="CPU threads for the network and the line detector (default: all cores)",
    )
    add_arguments(p, ExtractorConfig, title="extraction")


def _cache_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--no-cache",
        dest="cache",
        action="store_false",
        help="turn off the feature cache shared by output folders (an image extracted before with "
        "the same weights and options is copied from $PLLOC_FEATURE_CACHE or ~/.cache/plloc/features)",
    )


def _cluster_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group('distributed (Ray, pip install "plloc[cluster]")')
    g.add_argument(
        "--workers", type=int, default=None, help="start a local Ray instance with N worker processes"
    )
    g.add_argument("--cluster", default=None, help="join an existing Ray cluster at HOST:PORT")


def _match_flags(p: argparse.ArgumentParser, exclude: tuple[str, ...] = ()) -> None:
    from .match import MatchConfig
    from .matching import LineMatchConfig

    add_arguments(p, MatchConfig, exclude=exclude, title="matching")
    add_arguments(p, LineMatchConfig, title="line matching")


def build_parser() -> argparse.ArgumentParser:
    from .localization import LocalizationConfig
    from .mapping.reconstruction import ReconstructionConfig
    from .mapping.triangulation import TriangulationConfig

    parser = argparse.ArgumentParser(
        prog="plloc",
        description="Point-line local features, mapping and localization.",
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action="version", version=f"plloc {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging (and COLMAP's own log)")
    # -v after the command name too (``plloc reconstruct ... -v``); SUPPRESS keeps a
    # command's parser from resetting a -v given before the command name
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        default=argparse.SUPPRESS,
        help="debug logging (and COLMAP's own log)",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def cmd(name, help_):
        return sub.add_parser(
            name, help=help_, description=help_, formatter_class=_Formatter, parents=[common]
        )

    p = cmd("extract", "extract points and lines of every image in a folder (features.h5)")
    p.add_argument("image_dir", help="folder of images (searched recursively)")
    p.add_argument("-o", "--output", required=True, help="features.h5 to write (resumed when it exists)")
    p.add_argument("--overwrite", action="store_true", help="recompute instead of resuming")
    _cache_flag(p)
    _cluster_flags(p)
    _model_flags(p)
    p.set_defaults(func=_cmd_extract)

    p = cmd("lines", "detect line segments of one image (classical LSD)")
    p.add_argument("image", help="image file")
    p.add_argument("-o", "--output", default=None, help="PNG drawing of the segments")
    p.add_argument("--min-length", type=float, default=0.0, help="shortest segment kept (px)")
    p.set_defaults(func=_cmd_lines)

    p = cmd(
        "pairs", "write a pairs file (exhaustive, from the poses of a COLMAP model, by retrieval or sequence)"
    )
    p.add_argument("-o", "--output", required=True, help="pairs.txt to write ('name0 name1' per line)")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--image-dir", help="exhaustive pairs of the images in this folder")
    g.add_argument("--model", help="COLMAP model folder with known poses (nearest cameras)")
    g.add_argument(
        "--features", help="features.h5: pairs by image retrieval and/or sequence (with the flags below)"
    )
    p.add_argument(
        "--retrieval", type=int, default=None, help="with --features: the N most similar images (VLAD)"
    )
    p.add_argument(
        "--sequential", type=int, default=None, help="with --features: the next K images in name order"
    )
    p.add_argument("--num-neighbors", type=int, default=10, help="with --model: nearest cameras per image")
    p.add_argument(
        "--max-angle", type=float, default=60.0, help="with --model: max viewing-angle difference (deg)"
    )
    p.set_defaults(func=_cmd_pairs)

    p = cmd("match", "match points and lines of image pairs (features.h5 -> matches.h5)")
    p.add_argument("features", help="features.h5 from `plloc extract`")
    p.add_argument("--pairs", default=None, help="pairs file, 'name0 name1' per line")
    p.add_argument("--exhaustive", action="store_true", help="match every pair of images in features.h5")
    p.add_argument("-o", "--output", required=True, help="matches.h5 to write (resumed when it exists)")
    p.add_argument("--overwrite", action="store_true", help="recompute instead of resuming")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: all cores)")
    _cluster_flags(p)
    _match_flags(p)
    p.set_defaults(func=_cmd_match)

    p = cmd("show", "draw one image's features or a pair's matches to PNG")
    p.add_argument("names", nargs="+", help="image name(s) as stored in features.h5")
    p.add_argument("--image-dir", required=True, help="folder the names are relative to")
    p.add_argument("--features", required=True, help="features.h5")
    p.add_argument("--matches", default=None, help="matches.h5 (for a pair)")
    p.add_argument(
        "--homography", default=None, help="GT homography file (Oxford, integer-centre) to colour matches"
    )
    p.add_argument("-o", "--output", required=True, help="PNG to write")
    p.set_defaults(func=_cmd_show)

    p = cmd("triangulate", "triangulate points and lift 3D lines with known poses (COLMAP)")
    p.add_argument("--images", default=None, help="image folder (names as in the reference model)")
    p.add_argument("--reference", default=None, help="COLMAP model (text or binary) with the known poses")
    p.add_argument("--image-list", default=None, help="map only the reference images named in this file")
    p.add_argument("--dataset", default=None, choices=["eth3d"], help="read --scene from --root instead")
    p.add_argument("--scene", default=None, help="with --dataset: the scene name")
    p.add_argument("--root", default="datasets/eth3d", help="with --dataset: the dataset folder")
    p.add_argument(
        "-o", "--output", default=None, help="map folder (default with --dataset: outputs/eth3d/SCENE)"
    )
    p.add_argument("--overwrite", action="store_true", help="recompute the cached features and matches")
    p.add_argument(
        "--features",
        default=None,
        help="use this features.h5 (e.g. from `plloc convert --from hloc`), no extraction",
    )
    p.add_argument(
        "--matches", default=None, help="use this matches.h5 (with --features); its pairs are mapped"
    )
    _cache_flag(p)
    add_arguments(p, TriangulationConfig, title="mapping")
    _model_flags(p)
    _match_flags(p, exclude=("guided",))  # --guided is the pose-guided point matching here
    p.set_defaults(func=_cmd_triangulate)

    p = cmd("reconstruct", "structure-from-motion with unknown poses (COLMAP) + 3D lines")
    p.add_argument("--images", required=True, help="image folder (searched recursively)")
    p.add_argument("-o", "--output", required=True, help="output folder (caches, model/, lines.obj, ...)")
    p.add_argument(
        "--camera-params", default=None, help="known intrinsics, e.g. 525,525,320,240 (kept fixed)"
    )
    p.add_argument("--overwrite", action="store_true", help="recompute the cached features and matches")
    _cache_flag(p)
    add_arguments(p, ReconstructionConfig, title="SfM")
    _model_flags(p)
    p.set_defaults(func=_cmd_reconstruct)

    p = cmd(
        "view",
        'write a map as one interactive, self-contained HTML file (points, 3D lines, cameras; '
        'pip install "plloc[view]")',
    )
    p.add_argument("map", help="map folder of `plloc triangulate` / `plloc reconstruct` (or a COLMAP model)")
    p.add_argument("-o", "--output", default="map.html", help="HTML file to write")
    p.set_defaults(func=_cmd_view)

    p = cmd("localize", "point+line visual localization (7-Scenes or your own queries)")
    p.add_argument(
        "--scene", default=None, help="7-Scenes scene (e.g. stairs): map from TrainSplit, query TestSplit"
    )
    p.add_argument("--root", default="datasets/7scenes", help="with --scene: the 7-Scenes folder")
    p.add_argument(
        "--depth",
        default=None,
        help="with --scene: depth maps registered to the colour images "
        "(seq-XX/frame-XXXXXX.depth.png, mm) to depth-correct the map points",
    )
    p.add_argument(
        "--reference",
        default=None,
        help="with --scene: hloc's 7scenes_sfm_triangulated/SCENE/triangulated (the published protocol: "
        "SfM pseudo ground truth, list_test.txt); default: the dataset's KinectFusion poses",
    )
    p.add_argument("--map", default=None, help="map folder written by `plloc triangulate`")
    p.add_argument("--queries", default=None, help="query image folder (with --map)")
    p.add_argument("--intrinsics", default=None, help="'name MODEL W H params...' per query (with --map)")
    p.add_argument(
        "--retrieval",
        default=None,
        help="pairs file 'query db_image' (e.g. hloc's SCENE_top10.txt; default: plloc's VLAD)",
    )
    p.add_argument(
        "-o",
        "--output",
        default=None,
        help="poses.txt (--map), or the output folder (--scene: outputs/7scenes/SCENE)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="recompute the cached map features (--scene) and query results (--scene, --map)",
    )
    p.add_argument(
        "--no-adaptive-limit",
        dest="adaptive_limit",
        action="store_false",
        help="with --scene: triangulate the map once at COLMAP's 4 px, without the adaptive observation "
        "filter (`plloc triangulate --help`)",
    )
    add_arguments(p, LocalizationConfig, title="localization")
    _model_flags(p)
    p.set_defaults(func=_cmd_localize)

    p = cmd("convert", "convert features / matches between plloc's and hloc's h5 layouts")
    p.add_argument("input", help="features.h5 or matches.h5 (plloc's with --to, hloc's with --from)")
    p.add_argument("-o", "--output", required=True, help="file to write")
    p.add_argument("--to", choices=["hloc"], default=None, help="write hloc's layout")
    p.add_argument("--from", dest="from_", choices=["hloc"], default=None, help="read hloc's layout")
    p.add_argument(
        "--features", default=None, help="matches: the features file they belong to (plloc layout)"
    )
    p.add_argument(
        "--lines", default=None, help="--from hloc features: take the lines from this plloc features.h5"
    )
    p.add_argument(
        "--line-matches",
        default=None,
        help="--from hloc matches: take line matches from this plloc matches.h5",
    )
    p.add_argument("--pairs", default=None, help="--from hloc matches: the pairs to import")
    p.add_argument("--as-half", action="store_true", help="--to hloc features: float16, as hloc's as_half")
    p.set_defaults(func=_cmd_convert)

    p = cmd("demo", "synthetic scene -> point+line map -> localization table (no download)")
    p.add_argument("-o", "--output", default="plloc_demo", help="output folder")
    p.add_argument("--weights", default=None, help="upal (default) | fast | a checkpoint file")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: all cores)")
    p.set_defaults(func=_cmd_demo)

    p = cmd("train", "distil the UPAL network (resumes from <out>/last.pt)")
    p.add_argument(
        "config", help="JSON training config (examples: pipelines/train/*.json in plloc's source tree)"
    )
    p.add_argument("--steps", type=int, default=None, help="override the config's total steps")
    p.add_argument("--out", default=None, help="override the config's output folder")
    p.add_argument("--device", default=None, help="override the config's device (auto | cpu | cuda)")
    p.add_argument("--max-minutes", type=float, default=None, help="stop (and checkpoint) after this long")
    p.set_defaults(func=_cmd_train)

    p = cmd("export", "write a training checkpoint as shippable fp16 weights")
    p.add_argument("checkpoint", help="last.pt (or step_*.pt) of a training run")
    p.add_argument("-o", "--output", required=True, help="weights file to write (+ SHA256SUMS beside it)")
    p.set_defaults(func=_cmd_export)

    p = cmd("sample", "write a generated sample image (no download)")
    p.add_argument("-o", "--output", default="plloc_sample.png", help="image file to write")
    p.add_argument("--seed", type=int, default=0, help="random seed of the drawing")
    p.set_defaults(func=_cmd_sample)
    return parser


# Per command: the flags that name its inputs, and the names it writes inside an output folder
# (an input there would be replaced). One rule for all: ``io.refuse_outputs_in_inputs``.
_INPUTS = {
    "extract": ("image_dir", "weights"),
    "lines": ("image",),
    "pairs": ("image_dir", "model", "features"),
    "match": ("features", "pairs"),
    "show": ("image_dir", "features", "matches", "homography"),
    "triangulate": ("images", "reference", "image_list", "features", "matches", "weights", "root"),
    "reconstruct": ("images", "weights"),
    "localize": ("map", "queries", "intrinsics", "retrieval", "depth", "reference", "weights", "root"),
    "convert": ("input", "features", "lines", "line_matches", "pairs"),
    "demo": ("weights",),
    "train": ("config",),
    "export": ("checkpoint",),
    "view": ("map", "root"),
}
_MAP_FILES = ("model", "model.partial", "database.db", "map.json", "pairs.txt", "features.h5", "matches.h5")
_WRITTEN = {
    "triangulate": _MAP_FILES + ("lines.h5", "lines.obj", "lines.ply"),
    "reconstruct": _MAP_FILES + ("sfm.partial", "lines.h5", "lines.obj", "lines.ply"),
    "localize": ("map", "reference", "queries.jsonl"),
    "demo": ("scenes",),
}


def check_outputs(args: argparse.Namespace) -> None:
    """Refuse a command whose output is (or lies inside) one of its inputs, or whose output
    folder would rewrite an input (ValueError naming both)."""
    from .io import refuse_outputs_in_inputs

    out = getattr(args, "out" if args.command == "train" else "output", None)
    if out is None:
        return
    flag = "--out" if args.command == "train" else "-o"
    outputs = {flag: out}
    if args.command == "localize" and args.map:  # the files written beside poses.txt
        for ext in (".status", ".queries.jsonl"):
            outputs[f"{flag} ({ext})"] = Path(str(out) + ext)
    positional = {"extract": "image_dir", "lines": "image", "match": "features", "convert": "input",
                  "train": "config", "export": "checkpoint", "view": "map"}.get(args.command)  # fmt: skip
    inputs = {
        name if name == positional else "--" + name.replace("_", "-"): getattr(args, name)
        for name in _INPUTS.get(args.command, ())
        if getattr(args, name, None) is not None
    }
    written = _WRITTEN.get(args.command, ()) if args.command != "localize" or args.scene else ()
    refuse_outputs_in_inputs(outputs, inputs, written)


def _memory_message(args: argparse.Namespace) -> str:
    if any(hasattr(args, k) for k in ("resize", "max_side")):
        return (
            "out of memory. Extraction needs about 1 GB per megapixel the network sees: lower "
            "--max-side (or --resize), e.g. --max-side 1024, or free memory (ulimit -v limits it too)."
        )
    return "out of memory: free memory or work on fewer / smaller inputs."


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # a command-line run (not a call from Python): tune the process first
        from .runtime import exit_cleanly_on_sigterm, reexec_with_hugepages

        reexec_with_hugepages()
        exit_cleanly_on_sigterm()
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="[plloc %(levelname)s] %(message)s"
    )
    for stream in (sys.stdout, sys.stderr):  # a file name that is not UTF-8 prints escaped
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    import numpy as np

    try:
        check_outputs(args)
        return args.func(args)
    except MemoryError:
        print(f"plloc {args.command}: error: {_memory_message(args)}", file=sys.stderr)
        return 2
    except np.linalg.LinAlgError as e:  # degenerate numbers reached a solver
        names = [str(getattr(args, k)) for k in _INPUTS.get(args.command, ()) if getattr(args, k, None)]
        print(
            f"plloc {args.command}: error: a linear-algebra step failed ({e}): an input holds degenerate "
            f"values (NaN, zero or repeated cameras, poses or points). "
            f"Check {', '.join(names) or 'the inputs'}.",
            file=sys.stderr,
        )
        return 2
    except OSError as e:  # a missing path, permissions, full disk, ... : one line, not a traceback
        if not e.errno:  # plloc's own FileNotFoundError / ConnectionError: its message names the fix
            print(f"plloc {args.command}: error: {e}", file=sys.stderr)
            return 2
        where = f": {e.filename}" if getattr(e, "filename", None) else ""
        print(
            f"plloc {args.command}: error: {e.strerror or e}{where} "
            "(check that the path exists, is the one you meant, and is writable for outputs)",
            file=sys.stderr,
        )
        return 2
    except (ValueError, KeyError, RuntimeError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        if isinstance(e, RuntimeError) and "can't allocate memory" in str(e):  # torch under ulimit -v
            msg = f"{_memory_message(args)} ({str(e).strip().splitlines()[-1][:120]})"
        print(f"plloc {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except Exception as e:  # OpenCV's cv2.error (insufficient memory, an odd file) is no ValueError
        if not type(e).__module__.startswith("cv2"):
            raise
        last = (str(e).strip().splitlines() or [""])[-1][:160]
        fix = _memory_message(args) if "memory" in last.lower() else "check the input files named above"
        print(f"plloc {args.command}: error: OpenCV failed ({last}): {fix}", file=sys.stderr)
        return 2
    except Terminated:  # SIGTERM (exit_cleanly_on_sigterm); before its base class KeyboardInterrupt
        print("Terminated; rerun the same command to resume.", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("Interrupted; rerun the same command to resume.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
