"""The training half of ``device_train.sh run``: a 3-step smoke run of gpu.json, then gpu.json
within its time_budget_min into $PLLOC_DEVICE_OUT (a file, not stdin: the loader processes are
spawned and re-import it).

    PLLOC_DEVICE_OUT=DIR [PLLOC_DATA=.device_stage/data] \\
        [PLLOC_DEVICE_OVERRIDES='{"device": "cpu", ...}'] python -m pipelines.train.device_train

PLLOC_DATA: the data folder the config's ``${PLLOC_DATA}`` paths are read from (on a lent machine
the copy made by ``device_train.sh stage``: the data folder does not travel there).
PLLOC_DEVICE_DEADLINE_S (default 540): the whole script ends by then (the device tool's calls
last at most 600 s), the budgeted run stopping early if the pseudo-GT cache and the smoke run
took longer than planned; the weights of the step it stopped at are kept either way.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

CONFIG = Path(__file__).with_name("gpu.json")


def main() -> int:
    t0 = time.time()
    from plloc.train.config import TrainConfig
    from plloc.train.trainer import Trainer

    out = os.environ.get("PLLOC_DEVICE_OUT")
    if not out:
        sys.exit("Set PLLOC_DEVICE_OUT to the run folder (device_train.sh run sets it to $OUT/upal_gpu).")
    try:
        extra = json.loads(os.environ.get("PLLOC_DEVICE_OVERRIDES") or "{}")
        deadline = float(os.environ.get("PLLOC_DEVICE_DEADLINE_S") or 540)
    except ValueError as e:
        sys.exit(f"PLLOC_DEVICE_OVERRIDES must be JSON and PLLOC_DEVICE_DEADLINE_S a number: {e}.")
    # (absolute paths: the relative ones of a config are read from its folder)
    out, smoke_out = Path(out).resolve(), Path("runs/upal_gpu_smoke").resolve()
    shutil.rmtree(smoke_out, ignore_errors=True)  # a smoke test each call, never a resumed one
    smoke = {**extra, "steps": 3, "time_budget_min": 0, "eval_every": 3, "keep_every": 0}
    smoke["out"] = str(smoke_out)
    smoke["loader_workers"] = min(2, extra.get("loader_workers", 2))
    Trainer(TrainConfig.from_file(CONFIG, **smoke)).train()
    print(f"smoke run (pseudo-GT cache included): {time.time() - t0:.0f} s", flush=True)
    # keep_every beyond the steps: only the last step's weights (and average) are kept
    conf = TrainConfig.from_file(CONFIG, **{**extra, "out": str(out), "keep_every": 10**9})
    trainer = Trainer(conf)
    left = (deadline - (time.time() - t0)) / 60 - 0.5  # the last held-out check and the saves
    if conf.time_budget_min > left:  # the cache and the smoke run took longer: a shorter schedule,
        conf.time_budget_min = max(left, 0.05)  # not one cut off halfway down its lr
    trainer.train(max_minutes=min(conf.time_budget_min + 1.5, left) if conf.time_budget_min else left)
    if not (out / f"step_{trainer.step:06d}.pt").is_file():
        trainer.keep()  # stopped before the last step: keep the weights it reached
    print(f"done: step {trainer.step} of {trainer.conf.steps}, {time.time() - t0:.0f} s in all", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
