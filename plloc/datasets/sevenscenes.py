"""Microsoft 7-Scenes (and plloc's synthetic 7-Scenes-style scenes).

Layout under ``root/<scene>/``: ``seq-XX/frame-XXXXXX.color.png``, ``.depth.png`` and
``.pose.txt`` (4x4 camera-to-world), ``TrainSplit.txt`` / ``TestSplit.txt`` listing
``sequenceN`` lines. Intrinsics: the colour camera is used with the common
``PINHOLE 640 480 525 525 320 240`` (hloc's and LIMAP's choice); a scene folder may
override it with an ``intrinsics.txt`` line ``PINHOLE w h fx fy cx cy``.
Image names are ``seq-XX/frame-XXXXXX.color.png``; poses returned are cam_from_world.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SCENES = ["chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs"]
DEFAULT_CAMERA = {"model": "PINHOLE", "width": 640, "height": 480, "params": [525.0, 525.0, 320.0, 240.0]}


def scene_dir(root: str | Path, scene: str) -> Path:
    d = Path(root) / scene
    if not (d / "TrainSplit.txt").is_file():
        raise FileNotFoundError(
            f"7-Scenes scene '{scene}' not found under {Path(root)} (no {d / 'TrainSplit.txt'}). "
            f"Download it with: python datasets/download_7scenes.py --root {root} --scenes {scene}"
        )
    return d


def read_camera(d: Path) -> dict:
    f = d / "intrinsics.txt"
    if not f.is_file():
        return dict(DEFAULT_CAMERA)
    parts = f.read_text().split()
    return {
        "model": parts[0],
        "width": int(parts[1]),
        "height": int(parts[2]),
        "params": [float(v) for v in parts[3:]],
    }


def _sequences(d: Path, split: str) -> list[str]:
    seqs = []
    for line in (d / f"{split}Split.txt").read_text().split():
        digits = "".join(c for c in line if c.isdigit())
        if digits:
            seqs.append(f"seq-{int(digits):02d}")
    return seqs


def read_split(root: str | Path, scene: str, split: str) -> dict[str, np.ndarray]:
    """name -> 3x4 cam_from_world for the Train or Test split."""
    d = scene_dir(root, scene)
    out = {}
    for seq in _sequences(d, split):
        for pose_file in sorted((d / seq).glob("frame-*.pose.txt")):
            T = np.loadtxt(pose_file)  # camera-to-world
            if not np.isfinite(T).all():
                continue  # a few official frames have invalid poses
            R = T[:3, :3].T
            name = f"{seq}/{pose_file.name.replace('.pose.txt', '.color.png')}"
            out[name] = np.c_[R, -R @ T[:3, 3]]
    if not out:
        raise ValueError(f"No frames with poses in the {split} split of {d}.")
    return out


def published_split(reference: str | Path):
    """The published 7-Scenes protocol of hloc and LIMAP (Brachmann et al., ICCV 2021's SfM
    pseudo ground truth): ``reference`` is ``7scenes_sfm_triangulated/<scene>/triangulated``,
    a COLMAP model of every frame, with ``list_test.txt`` naming the test frames.
    Returns (model, training names, test names); the test frames' poses in the model are
    the ground truth, the training frames (with their model poses) make the map."""
    from ..mapping.colmap import read_reference

    reference = Path(reference)
    rec = read_reference(reference)
    lst = reference / "list_test.txt"
    if not lst.is_file():
        raise FileNotFoundError(
            f"{lst} not found: --reference must be hloc's "
            "7scenes_sfm_triangulated/<scene>/triangulated folder."
        )
    test = [ln.strip() for ln in lst.read_text().splitlines() if ln.strip()]
    names = {im.name for im in rec.images.values()}
    missing = sorted(set(test) - names)
    if missing:
        raise ValueError(f"{len(missing)} test frame(s) of {lst} are not in the model: {missing[:3]}.")
    train = sorted(names - set(test))
    if not train:
        raise ValueError(f"The model {reference} has no training frames (every image is in list_test.txt).")
    return rec, train, sorted(test)


def reference_model(poses: dict[str, np.ndarray], camera: dict, output: str | Path):
    """A COLMAP model (one camera, the given poses, no points) written to ``output``."""
    from ..runtime import import_pycolmap

    pycolmap = import_pycolmap()

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(
        model=camera["model"],
        width=camera["width"],
        height=camera["height"],
        params=camera["params"],
        camera_id=1,
    )
    rec.add_camera(cam)
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(cam.sensor_id)
    rec.add_rig(rig)
    for k, name in enumerate(sorted(poses), 1):
        P = poses[name]
        frame = pycolmap.Frame(frame_id=k, rig_id=1)
        frame.add_data_id(pycolmap.data_t(cam.sensor_id, k))
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(P[:, :3]), P[:, 3])
        rec.add_frame(frame)
        im = pycolmap.Image(name=name, camera_id=1, image_id=k, frame_id=k)
        rec.add_image(im)
        rec.register_frame(k)
    Path(output).mkdir(parents=True, exist_ok=True)
    rec.write_text(str(output))
    return rec
