"""The fast model (``--weights fast``): its CPU inference path, its training, its identity."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

import plloc
from plloc.models.fast import DF_RADIUS
from plloc.models.upal import UPAL, concat_parts, pad_to_stride
from plloc.models.weights import load_network
from plloc.sample import sample_image
from plloc.train.fast_df import FastDFConfig, build_cache, fast_network, train_fast_df


def _random_bn(module: torch.nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)


@pytest.fixture(scope="module")
def fast_random() -> UPAL:
    """The embedded point branch with a random fast head (a non-trivial field: bias > 0)."""
    torch.manual_seed(0)
    teacher, _, _ = load_network(None)
    net = fast_network(teacher)
    _random_bn(net.fast_distance_field_branch)
    net.fast_distance_field_branch.out.bias.data += 1.0
    return net.eval()


def test_lazy_inference_equals_the_materialised_path(fast_random):
    """The CPU path (parts projected at their own resolution, Fn sampled on demand) gives the
    heatmap, field and descriptors of the plain path that builds Fn (an image that needs
    padding, points on and beyond the border)."""
    img = torch.rand(1, 3, 100, 130)
    ref = fast_random.forward_dense(img)  # gradients on: the materialised path
    fused = fast_random.fused().to(memory_format=torch.channels_last)
    with torch.inference_mode():
        out = fused.forward_dense(img.contiguous(memory_format=torch.channels_last))
        assert not isinstance(out.features, torch.Tensor)  # the lazy path ran
        pts = torch.rand(300, 2) * torch.tensor([129.0, 99.0])
        pts[:4] = torch.tensor([[0.0, 0.0], [129.0, 99.0], [128.6, 98.2], [-0.4, 5.0]])
        d_lazy = fused.descriptor_branch(out.features, pts)
        d_ref = fused.descriptor_branch(ref.features[0].detach(), pts)
    assert out.heatmap.shape == ref.heatmap.shape == (1, 1, 100, 130)
    assert torch.allclose(out.heatmap, ref.heatmap.detach(), atol=1e-5)
    assert ref.distance_field.std() > 1e-3
    assert torch.allclose(out.distance_field, ref.distance_field.detach(), atol=1e-5)
    assert torch.allclose(d_lazy, d_ref, atol=1e-5)


def test_training_windows_see_what_the_whole_image_gives(fast_random, tmp_path):
    """Every pixel the distillation loss reads gets the value the head computes on the whole
    image (its 3x3 layers' zero padding only where the window edge is the image border)."""
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), sample_image(150, 110, seed=3)[:, :, ::-1])
    teacher = UPAL().eval()
    samples = build_cache(teacher, [path], True, 4, 64, 0, "test")
    assert len(samples) == 8
    head = fast_random.fast_distance_field_branch.eval()
    from plloc.image import read_image, to_float_rgb

    rgb = to_float_rgb(read_image(path))[None]
    for s in samples:
        _, mirrored, r, c = s.origin
        x = rgb.flip(-1) if mirrored else rgb
        with torch.no_grad():
            xp, crop, _, _ = pad_to_stride(x)
            whole = head(teacher.encoder_backbone.parts(xp), crop)[..., r : r + 64, c : c + 64]
            win = head.head(head.project_concat(s.feats.float()))
        m = s.mask
        assert m.sum() > 0.8 * m.numel()
        assert torch.allclose(win[m], whole[m], atol=2e-2), (win - whole)[m].abs().max()
        assert not torch.allclose(win, whole, atol=2e-2) or m.all()  # the masked edge differs


@pytest.mark.slow
def test_fast_training_writes_a_fast_checkpoint_and_resumes(tmp_path):
    imgs = tmp_path / "imgs" / "set"
    imgs.mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(imgs / f"{i}.png"), sample_image(96, 64, seed=i))
    teacher = tmp_path / "teacher.pt"
    torch.manual_seed(0)
    torch.save({"plloc_checkpoint": 1, "model": UPAL().state_dict(), "config": {}}, teacher)
    conf = {
        "kind": "fast_df", "images": ["imgs/set"], "exclude": [], "holdout": ["set/2"],
        "teacher": "teacher.pt", "out": "run", "steps": 3, "batch_size": 2, "windows": 2,
        "window": 48, "eval_every": 2, "warmup": 1, "flip": False,
    }  # fmt: skip
    cfg = tmp_path / "fast.json"
    cfg.write_text(json.dumps(conf))
    best = train_fast_df(FastDFConfig.from_file(cfg))
    net, kind, stored = load_network(best)
    assert kind == "plloc" and net.is_fast and net.distance_field_branch is None
    assert stored["kind"] == "fast_df"
    # the point branch is the teacher's, untouched
    t, _, _ = load_network(teacher)
    for k, v in t.state_dict().items():
        if not k.startswith("distance_field_branch."):
            assert torch.equal(net.state_dict()[k], v), k
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["best_step"] in (2, 3)
    assert train_fast_df(FastDFConfig.from_file(cfg)) == best  # done: nothing to resume
    cfg.write_text(json.dumps({**conf, "lr": 0.01}))
    with pytest.raises(ValueError, match="other inputs"):
        train_fast_df(FastDFConfig.from_file(cfg))
    from fractions import Fraction

    torch.save({"model": {}, "x": Fraction(1, 2)}, tmp_path / "run" / "last.pt")  # Python objects
    with pytest.raises(ValueError, match="Python objects"):
        train_fast_df(FastDFConfig.from_file(cfg))
    cfg.write_text(json.dumps({**conf, "kind": "upal"}))
    with pytest.raises(ValueError, match="fast_df"):
        FastDFConfig.from_file(cfg)
    with pytest.raises(ValueError, match="width"):
        FastDFConfig.from_dict({"width": 8})


def test_embedded_fast_model_shares_the_points_not_the_identity():
    img = sample_image(320, 240, seed=5)
    default, fast = plloc.load_model(precision="fp32"), plloc.load_model("fast", precision="fp32")
    assert fast.net.is_fast and not default.net.is_fast
    assert fast.weights_sha256 != default.weights_sha256
    assert fast.describe() != default.describe()
    assert plloc.load_model("default").weights_sha256 == default.weights_sha256
    fd, ff = default.extract(img), fast.extract(img)
    # the same keypoints and descriptors up to float32 rounding (which can reorder near-equal
    # scores, so they are paired by position)
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(ff.keypoints).query(fd.keypoints)
    same = dist < 1e-3
    assert same.mean() > 0.99
    assert np.abs(fd.descriptors[same] - ff.descriptors[idx[same]]).max() < 1e-4
    assert len(ff.lines) > 0.5 * len(fd.lines) > 0
    assert ff.distance_field.min() >= 0 and ff.distance_field.max() <= DF_RADIUS + 1e-4


def test_unknown_embedded_name_is_a_missing_file():
    with pytest.raises(FileNotFoundError, match="fastest"):
        plloc.load_model("fastest")


def test_concat_parts_is_the_encoder_map():
    net = UPAL().eval()
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.equal(concat_parts(net.encoder_backbone.parts(x)), net.encoder_backbone(x))


def test_a_map_of_one_model_refuses_queries_of_the_other():
    """``localize --map``'s check: features of the default model and of the fast one never mix,
    and the message names the --weights that fits the map."""
    from plloc.localization import LocalizationMap

    default, fast = plloc.load_model(), plloc.load_model("fast")

    def map_of(model) -> LocalizationMap:
        return LocalizationMap(
            names=[], features={}, point_ids={}, xyz={}, line_segments={}, vlad=None,
            global_desc=np.zeros((0, 1)), features_identity=model.describe(),
            weights_file=model.weights_file, map_dir=None,
        )  # fmt: skip

    map_of(default).check_extractor(default)
    map_of(fast).check_extractor(fast)
    with pytest.raises(ValueError, match="--weights fast"):
        map_of(fast).check_extractor(default)
    with pytest.raises(ValueError, match="omit --weights"):
        map_of(default).check_extractor(fast)
