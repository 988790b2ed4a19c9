"""Extraction and matching fanned out over a Ray cluster (``plloc[cluster]``).

``RayPool(workers=N)`` starts a local Ray instance with N worker processes;
``RayPool(cluster="HOST:PORT")`` joins an existing cluster. ``extract.run`` and
``match.run`` take it as ``pool=``: the images (pairs) still to do are split round-robin over
the workers; each worker (a Ray actor that loads the model once) runs the single-process stage
on its share into its own shard file, ``<output>.shards/shard_NNN.h5``, with the same layout and
identity as the output; the driver then copies the shards' complete groups into the output's
partial file and commits it as the single-process path does. A killed worker leaves its shard
partial; the next run merges what it finished and redoes the rest. Nothing partial is merged:
only groups marked complete, from shards whose identity is the output's.

Results equal those of one process running with the workers' thread count (per worker:
``threads``, default the cores divided by the workers), byte for byte: each image and pair
is computed by the same code with the same number of threads. Across thread counts,
keypoints and lines are identical and descriptors and scores agree to float rounding.

On several machines: ``ray start --head`` on one, ``ray start --address HEAD:6379`` on the
others (each with plloc installed and the images and output folder at the same paths, e.g. a
shared file system), then ``plloc extract ... --cluster HEAD:6379``. COLMAP's mapper and the 3D
line lifting stay on the driver's machine (``pycolmap.global_mapping`` is the choice for large
collections).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from .shards import shard_dir

logger = logging.getLogger(__name__)


def _ray():
    try:
        import ray
    except ImportError:
        raise ValueError('--workers / --cluster need Ray: pip install "plloc[cluster]".') from None
    return ray


class _Worker:
    """A Ray actor: loads the model once, runs the single-process stages on its share."""

    def __init__(self, model_spec: dict | None, threads: int):
        from .runtime import set_threads

        set_threads(threads)
        self.model = None
        if model_spec is not None:
            from .extractor import load_model

            self.model = load_model(
                model_spec["weights"], device=model_spec["device"], **model_spec["options"]
            )

    def extract(self, image_dir: str, names: list[str], shard: str) -> str:
        from . import extract

        return str(extract.run(self.model, image_dir, shard, names=names))

    def match(self, features: str, pairs: list[tuple[str, str]], shard: str, config: dict) -> str:
        from . import match

        return str(match.run(features, pairs, shard, match.MatchConfig.from_dict(config)))


class RayPool:
    """Ray workers for ``extract.run(pool=...)`` and ``match.run(pool=...)``."""

    def __init__(self, workers: int | None = None, cluster: str | None = None, threads: int | None = None):
        ray = self.ray = _ray()
        if workers is not None and workers < 1:
            raise ValueError(f"--workers must be >= 1, got {workers}.")
        self.started = not ray.is_initialized()
        if self.started:
            if cluster:
                ray.init(address=cluster, log_to_driver=False)
            else:
                ray.init(
                    num_cpus=workers or os.cpu_count(),
                    include_dashboard=False,
                    log_to_driver=False,
                    runtime_env={"env_vars": {"OMP_WAIT_POLICY": "PASSIVE"}},
                )
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = workers or cpus
        self.threads = threads or max(1, (os.cpu_count() or 1) // self.workers)
        self._actors: dict = {}

    def _get(self, key, model_spec):
        if key not in self._actors:
            cls = self.ray.remote(num_cpus=1)(_Worker)
            self._actors[key] = [cls.remote(model_spec, self.threads) for _ in range(self.workers)]
        return self._actors[key]

    def _run(self, calls, what: str) -> None:
        from tqdm import tqdm

        pending = list(calls)
        with tqdm(total=len(pending), desc=f"{what} shards", unit="shard") as bar:
            while pending:
                done, pending = self.ray.wait(pending, num_returns=1)
                try:
                    self.ray.get(done[0])
                except Exception as e:  # noqa: BLE001 - Ray wraps the worker's error
                    last = str(e).strip().splitlines()[-1][:200] if str(e).strip() else ""
                    raise RuntimeError(
                        f"A {what} worker failed ({type(e).__name__}: {last}); "
                        "what the workers finished is kept: rerun the same command to resume."
                    ) from None
                bar.update()

    def extract(self, model_spec: dict, image_dir: Path, names: list[str], output: Path) -> None:
        actors = self._get(("extract", repr(model_spec)), model_spec)
        folder = shard_dir(output)
        folder.mkdir(parents=True, exist_ok=True)
        calls = [
            a.extract.remote(str(image_dir), names[k :: len(actors)], str(folder / f"shard_{k:03d}.h5"))
            for k, a in enumerate(actors)
            if names[k :: len(actors)]
        ]
        self._run(calls, "extract")

    def match(self, features: Path, pairs: list[tuple[str, str]], output: Path, config: dict) -> None:
        actors = self._get(("match",), None)
        folder = shard_dir(output)
        folder.mkdir(parents=True, exist_ok=True)
        calls = [
            a.match.remote(str(features), pairs[k :: len(actors)], str(folder / f"shard_{k:03d}.h5"), config)
            for k, a in enumerate(actors)
            if pairs[k :: len(actors)]
        ]
        self._run(calls, "match")

    def close(self) -> None:
        for actors in self._actors.values():
            for a in actors:
                self.ray.kill(a)
        self._actors.clear()
        if self.started:
            self.ray.shutdown()

    def __enter__(self) -> RayPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
