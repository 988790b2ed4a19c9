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
    except (FileNotFoundError, ValueError, KeyError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"plloc {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("Interrupted; rerun the same command to resume.", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
