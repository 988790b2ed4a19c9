"""The mission's command at full size: a synthetic 7-Scenes scene the size of Stairs
(2000 training frames, 1000 test frames, 640 x 480) through ``plloc localize --scene``.

    python -m pipelines.benchmark_stairs [--sizes 2000:1000] [--root /tmp/plloc_stairs]

For each size TRAIN:TEST, plloc's synthetic room (``plloc.synthetic.write_7scenes``, one
camera path per split; rendered once, resumable) is mapped and localized by
``plloc localize --scene`` in a fresh process. Printed per size: the command's own stage
table (``timings.json``: wall time, items, seconds per item, peak memory at the end of
each stage), its total wall time and peak RSS, and the recall at (5 cm, 5 deg). With several
sizes, the last table compares each stage's seconds per item between the smallest and the
largest size: a ratio well above 1 is a stage that grows faster than linearly.

A killed run resumes (rendering, extraction and matching keep what they finished):
run the same command again.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from pipelines.common import parse


def parse_size(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        msg = f"sizes are TRAIN:TEST frame counts, e.g. 2000:1000, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if a < 2 or b < 1:
        raise argparse.ArgumentTypeError(f"need >= 2 training and >= 1 test frames, got {text!r}")
    return a, b


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=parse_size, nargs="+", default=[(2000, 1000)])
    ap.add_argument("--root", type=Path, default=Path("/tmp/plloc_stairs"))
    ap.add_argument("--render-workers", type=int, default=2)
    ap.add_argument("extra", nargs="*", help="further options for plloc localize (after --)")
    args = parse(ap)

    from plloc.runtime import format_stages
    from plloc.synthetic import write_7scenes

    results = {}
    for n_train, n_test in args.sizes:
        tag = f"stairs_{n_train}_{n_test}"
        scene_root = args.root / "7scenes"
        t = time.perf_counter()
        write_7scenes(
            scene_root / tag, n_train=n_train, n_test=n_test, workers=args.render_workers, resume=True
        )
        render_s = time.perf_counter() - t
        out = args.root / f"out_{tag}"
        cmd = [sys.executable, "-m", "plloc", "localize", "--scene", tag, "--root", str(scene_root)]
        cmd += ["-o", str(out)]
        t = time.perf_counter()
        proc = subprocess.run([*cmd, *args.extra], capture_output=True, text=True)
        wall = time.perf_counter() - t
        if proc.returncode != 0:
            print(f"{tag}: plloc localize failed ({proc.returncode})\n{proc.stderr[-3000:]}")
            continue
        stages = json.loads((out / "timings.json").read_text())
        peak = max(s["peak_rss_mb"] or 0 for s in stages)  # the plloc process's own peak
        results[(n_train, n_test)] = stages
        lines = proc.stdout.splitlines()
        first = next((k for k, ln in enumerate(lines) if ln.startswith("points")), 1)
        table = lines[first - 1 : first] + [ln for ln in lines if ln.startswith("points")]
        print(f"\n## {n_train} training + {n_test} test frames (640 x 480), rendered in {render_s:.0f} s")
        print(" ".join(cmd))
        print("\n".join(table))
        print(format_stages(stages))
        print(f"{'total (process)':<28}{wall:>9.1f}{'':>8}{'':>9}{peak:>13.0f}", flush=True)
    if len(results) >= 2:
        small, large = min(results), max(results)
        print(f"\n## growth: seconds per item at {large[0]}:{large[1]} / at {small[0]}:{small[1]}")
        a = {s["stage"]: s for s in results[small]}
        for s in results[large]:
            r = a.get(s["stage"])
            if r and s.get("count") and r.get("count") and r["seconds"] > 0:
                ratio = (s["seconds"] / s["count"]) / (r["seconds"] / r["count"])
                print(f"{s['stage']:<28}{ratio:>8.2f}x")


if __name__ == "__main__":
    main()
