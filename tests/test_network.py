import numpy as np
import pytest
import torch

import plloc
from plloc.extractor import cpu_supports_bf16
from plloc.models.deform import deform_conv3x3
from plloc.models.upal import UPAL, bilinear_sample, dkd
from plloc.models.weights import build_from_state_dict, load_network

from .conftest import shared_path


def test_parameter_count():
    assert sum(p.numel() for p in UPAL().parameters()) == 788_397


def _deform_reference(x, offset, weight):
    """Brute-force DCNv1: loop over output pixels and taps, bilinear with zeros outside."""
    _, c, h, w = x.shape
    out = torch.zeros(weight.shape[0], h, w, dtype=torch.float64)
    img = x[0].double()

    def sample(y, xx):
        y0, x0 = int(np.floor(y)), int(np.floor(xx))
        v = torch.zeros(c, dtype=torch.float64)
        for yy in (y0, y0 + 1):
            for xc in (x0, x0 + 1):
                if 0 <= yy < h and 0 <= xc < w:
                    v += img[:, yy, xc] * (1 - abs(y - yy)) * (1 - abs(xx - xc))
        return v

    for i in range(h):
        for j in range(w):
            for k in range(9):
                dy, dx = offset[0, 2 * k, i, j].item(), offset[0, 2 * k + 1, i, j].item()
                v = sample(i + k // 3 - 1 + dy, j + k % 3 - 1 + dx)
                out[:, i, j] += weight[:, :, k // 3, k % 3].double() @ v
    return out


def test_deform_conv_matches_brute_force():
    x = torch.randn(1, 3, 6, 7)
    offset = torch.randn(1, 18, 6, 7) * 1.5
    weight = torch.randn(4, 3, 3, 3)
    got = deform_conv3x3(x, offset, weight)[0].double()
    assert torch.allclose(got, _deform_reference(x, offset, weight), atol=1e-4)
    # zero offsets reduce to a plain convolution
    plain = torch.nn.functional.conv2d(x, weight, padding=1)
    assert torch.allclose(deform_conv3x3(x, torch.zeros_like(offset), weight), plain, atol=1e-5)


@pytest.mark.skipif(not cpu_supports_bf16(), reason="CPU without bf16")
def test_deform_conv_samples_at_fp32_positions_under_bf16():
    """Under bf16 autocast only the values are bf16: the sampling positions stay fp32. A bf16
    position of pixel 100 is rounded to a multiple of 0.5 px (its grid coordinate to 1/256 of
    the map), which cost the embedded model 0.015 of its castle-P19 precision."""
    h, w = 8, 200
    cols = torch.arange(w, dtype=torch.float32)
    x = torch.sin(cols / 7.0).expand(1, 1, h, w).contiguous()  # smooth, |value| <= 1
    offset = torch.zeros(1, 18, h, w)
    offset[:, 9] = 0.3  # the centre tap (k = 4) looks 0.3 px to the right
    weight = torch.zeros(1, 1, 3, 3)
    weight[0, 0, 1, 1] = 1.0
    want = torch.sin((cols + 0.3) / 7.0)[1:-1]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = deform_conv3x3(x.to(torch.bfloat16), offset, weight)
    err = (got[0, 0, 4, 1:-1].float() - want).abs().max().item()
    assert err < 0.01  # bf16 rounding of the values only (positions in bf16: about 0.05)


def test_bf16_defects_emulated_on_request_only():
    """``emulate_bf16_defects`` (a training diagnostic) brings back both defects the fixes above
    removed, whatever the autocast state, and switching it off restores the fp32 outputs."""
    from plloc.models.upal import emulate_bf16_defects

    h, w = 8, 200
    cols = torch.arange(w, dtype=torch.float32)
    x = torch.sin(cols / 7.0).expand(1, 1, h, w).contiguous()
    offset = torch.zeros(1, 18, h, w)
    offset[:, 9] = 0.3
    weight = torch.zeros(1, 1, 3, 3)
    weight[0, 0, 1, 1] = 1.0
    want = torch.sin((cols + 0.3) / 7.0)[1:-1]
    err = lambda got: (got[0, 0, 4, 1:-1] - want).abs().max().item()  # noqa: E731
    assert err(deform_conv3x3(x, offset, weight)) < 0.005  # linear interpolation of the sine
    assert err(deform_conv3x3(x, offset, weight, bf16_positions=True)) > 0.02  # positions rounded

    torch.manual_seed(0)
    net = UPAL().eval()
    net.keypoint_and_junction_branch.score_head[-1].weight.data *= 10  # logits up to about 12
    feats = torch.randn(1, 128, 40, 40) * 4
    with torch.no_grad():
        ref = net.keypoint_and_junction_branch(feats)
        emulate_bf16_defects(net)
        assert all(
            m.bf16_positions for m in (net.encoder_backbone.block3.conv1, net.encoder_backbone.block4.conv1)
        )
        low = net.keypoint_and_junction_branch(feats)
        emulate_bf16_defects(net, on=False)
        back = net.keypoint_and_junction_branch(feats)
    assert torch.equal(back, ref)
    assert (low - ref).abs().max() < 0.05
    near_one = (ref > 0.999) & (ref < 1.0)  # fp32 keeps these apart; bf16 rounds them to 1.0
    assert near_one.sum() > 10
    assert (low[near_one] == 1.0).all()

    # the module reads its flag (non-zero offsets on a wide map), and the fused inference path
    # (scores from Fn x ||F||) emulates the score head as the eager one does
    conv = net.encoder_backbone.block4.conv1
    torch.nn.init.normal_(conv.offset_conv.weight, std=0.5)
    fmap = torch.randn(1, conv.offset_conv.in_channels, 6, 150)
    image = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        plain = conv(fmap)
        emulate_bf16_defects(net)
        assert not torch.allclose(conv(fmap), plain, atol=1e-3)
        eager = net.keypoint_and_junction_branch(net.encoder_backbone(image))
        fused = net.forward_dense(image).heatmap
        emulate_bf16_defects(net, on=False)
    assert (fused - eager[..., : fused.shape[-2], : fused.shape[-1]]).abs().max() < 0.05


def test_bilinear_sample_matches_grid_sample():
    feats = torch.randn(5, 9, 11)
    pts = torch.tensor([[0.0, 0.0], [10.0, 8.0], [3.3, 4.7], [-0.5, 2.0], [10.6, 8.9], [-3.0, -3.0]])
    grid = (2 * pts / torch.tensor([10.0, 8.0]) - 1).view(1, 1, -1, 2)
    ref = torch.nn.functional.grid_sample(feats[None], grid, align_corners=True)[0, :, 0].T
    assert torch.allclose(bilinear_sample(feats, pts), ref, atol=1e-5)


def test_dkd_finds_peaks_with_subpixel_offset():
    heat = torch.zeros(1, 40, 50)
    heat[0, 10, 20] = 1.0
    heat[0, 10, 21] = 0.9  # softmax weights: 1, exp(-0.1 / 0.1) and exp(-1 / 0.1) for 47 zeros
    heat[0, 30, 35] = 0.8
    kpts, scores, _ = dkd(heat, max_keypoints=10, radius=3)
    assert len(kpts) == 2
    # the zero cells' dx sum to -1 (a symmetric window minus the cell at dx = +1)
    shift = (np.exp(-1) - np.exp(-10)) / (1 + np.exp(-1) + 47 * np.exp(-10))
    assert torch.allclose(kpts[0], torch.tensor([20 + shift, 10.0], dtype=torch.float32), atol=1e-4)
    assert torch.allclose(kpts[1], torch.tensor([35.0, 30.0]), atol=1e-3)
    assert scores[1] == pytest.approx(0.8, abs=1e-5)


def test_official_upal_layout_loads(tmp_path):
    net = UPAL()
    sd = {"module.extractor." + k: v for k, v in net.state_dict().items()}
    sd["module.matcher.something"] = torch.zeros(1)  # dropped: not under extractor.
    path = tmp_path / "upal.tar"
    torch.save({"model": sd, "epoch": 3}, path)
    loaded, kind, _ = load_network(path)
    assert kind == "upal" and loaded.has_distance_field
    for k, v in net.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)


def test_mismatched_checkpoint_names_keys(tmp_path):
    sd = UPAL().state_dict()
    del sd["encoder_backbone.conv4.weight"]
    sd["encoder_backbone.bogus"] = torch.zeros(1)
    with pytest.raises(ValueError, match=r"missing keys \['encoder_backbone.conv4.weight'\].*unexpected"):
        build_from_state_dict(sd)
    path = tmp_path / "junk.pt"
    torch.save({"foo": torch.zeros(2)}, path)
    with pytest.raises(ValueError, match="not a UPAL/ALIKED/plloc checkpoint"):
        load_network(path)
    (tmp_path / "text.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="Cannot read checkpoint.*not a torch checkpoint file"):
        load_network(tmp_path / "text.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(ValueError, match="the file is empty"):
        load_network(tmp_path / "empty.pt")
    import pathlib

    torch.save({"model": pathlib.PurePosixPath("a")}, tmp_path / "objects.pt")  # a pickled class
    with pytest.raises(ValueError, match="holds Python objects"):
        load_network(tmp_path / "objects.pt")


@pytest.mark.parametrize("name,samples", [("aliked-n16.pth", 16), ("aliked-n32.pth", 32)])
def test_aliked_checkpoints_load(name, samples):
    net, kind, _ = load_network(shared_path("teachers", name))
    assert kind == "aliked" and not net.has_distance_field
    assert net.descriptor_branch.num_samples == samples


def test_extract_outputs_random_weights(random_checkpoint):
    from plloc.sample import sample_image

    model = plloc.load_model(random_checkpoint, device="cpu", precision="fp32", max_keypoints=300)
    img = sample_image(320, 240)
    f = model.extract(img)
    assert f.image_size == (320, 240)
    assert f.keypoints.shape == (300, 2) and f.keypoints.dtype == np.float32
    assert f.descriptors.shape == (300, 128)
    assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1, atol=1e-4)
    assert (f.keypoints >= 0).all() and (f.keypoints[:, 0] <= 320).all() and (f.keypoints[:, 1] <= 240).all()
    assert (
        f.distance_field.shape == (240, 320)
        and (f.distance_field > 0).all()
        and (f.distance_field <= 5).all()
    )
    assert f.lines.shape[1:] == (2, 2) and f.line_descriptors.shape == (len(f.lines), 2, 128)
    # resizing maps coordinates back to the original image
    g = model.extract(img, resize=160)
    assert g.image_size == (320, 240)
    assert g.keypoints[:, 0].max() > 200 and g.keypoints[:, 1].max() > 150


def test_extract_edge_cases(random_checkpoint):
    model = plloc.load_model(random_checkpoint, device="cpu", precision="fp32", max_keypoints=50)
    blank = model.extract(np.zeros((64, 64, 3), np.uint8))
    assert len(blank.lines) == 0 and blank.descriptors.shape[1] == 128
    with pytest.warns(UserWarning, match="too small"):
        tiny = model.extract(np.zeros((5, 5), np.uint8))
    assert len(tiny) == 0 and tiny.image_size == (5, 5)
    rng = np.random.default_rng(0)
    rgba = rng.integers(0, 255, (48, 40, 4), dtype=np.uint8)
    assert model.extract(rgba).image_size == (40, 48)
    deep = (rng.random((48, 40)) * 65535).astype(np.uint16)
    assert model.extract(deep).image_size == (40, 48)
    with pytest.raises(ValueError, match="NaN"):
        model.extract(np.full((32, 32), np.nan, np.float32))
    with pytest.raises(ValueError, match="Unsupported image shape"):
        model.extract(np.zeros((4, 32, 32, 3), np.uint8))
    # tensors: uint8 means 0-255 (it was clamped to [0, 1] as if float: a near-white image);
    # floats on another scale (0-255, mean / std) and integers beyond 8 bits are refused
    grey = rng.integers(0, 255, (48, 40), dtype=np.uint8)
    want = model.extract(grey)
    got = model.extract(torch.from_numpy(grey))
    assert np.array_equal(got.keypoints, want.keypoints) and len(want) > 0
    with pytest.raises(ValueError, match=r"must be in \[0, 1\], got values up to 25"):
        model.extract(torch.from_numpy(grey).float())
    with pytest.raises(ValueError, match="normalised by a mean"):
        model.extract((grey.astype(np.float32) / 255 - 0.45) / 0.22)
    # bicubic overshoot (a few percent past [0, 1]) is clamped, as an 8-bit image would be
    over = grey.astype(np.float32) / 255 * 1.08 - 0.04
    assert len(model.extract(over)) > 0 and len(model.extract(torch.from_numpy(over))) > 0
    # an integral float resize is the integer it spells
    assert model.extract(grey, resize=40.0).image_size == (40, 48)
    with pytest.raises(ValueError, match="must hold 8-bit values"):
        model.extract(grey.astype(np.int32) * 256)
    # per-call overrides are validated like the config
    for kw in ({"max_keypoints": -1}, {"resize": 0}, {"max_lines": -2}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            model.extract(grey, **kw)
    with pytest.raises(ValueError, match="Unknown extractor option"):
        plloc.load_model(random_checkpoint, max_keypoint=3)


def test_missing_embedded_weights_is_a_clear_error(monkeypatch, tmp_path):
    from plloc.models import weights

    monkeypatch.setattr(weights, "EMBEDDED_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="Pass weights explicitly"):
        plloc.load_model(None)


def test_embedded_weights_load_verified_and_detect_lines(monkeypatch, tmp_path):
    import shutil

    from plloc.models import weights
    from plloc.sample import sample_image

    path = weights.embedded_weights()  # shipped in the package; checksum verified
    assert path.stat().st_size <= 4 * 1024 * 1024
    model = plloc.load_model(device="cpu", max_keypoints=256)
    assert model.kind == "plloc" and model.has_distance_field
    f = model.extract(sample_image())
    assert len(f.keypoints) == 256 and len(f.lines) > 20  # DF-mode lines on the generated image
    assert np.nanmin(f.distance_field) >= 0 and np.nanmax(f.distance_field) <= 5.0 + 1e-4
    # a corrupted copy is refused by the checksum
    shutil.copytree(path.parent, tmp_path / "w")
    data = bytearray((tmp_path / "w" / path.name).read_bytes())
    data[-100] ^= 0xFF
    (tmp_path / "w" / path.name).write_bytes(bytes(data))
    monkeypatch.setattr(weights, "EMBEDDED_DIR", tmp_path / "w")
    with pytest.raises(ValueError, match="Checksum mismatch"):
        plloc.load_model()


def test_bf16_scores_have_no_plateaus():
    """Scores stay fp32 under bf16 autocast: bf16 rounds strong corners to exactly 1.0,
    NMS keeps such plateaus whole and soft-argmax stacks their keypoints on one spot."""
    from scipy.spatial import cKDTree

    from plloc import synthetic

    torch.manual_seed(0)
    net = UPAL().eval()
    feats = torch.randn(1, 128, 40, 40) * 4
    with torch.no_grad():
        ref = net.keypoint_and_junction_branch(feats)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = net.keypoint_and_junction_branch(feats)
    assert low.dtype == torch.float32
    assert (low - ref).abs().max() < 0.02  # only the 128 -> 8 projection runs in bf16

    scene = synthetic.make_scene(0)
    R, t = synthetic.camera_path(3, 0)[1]
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    img, _ = synthetic.render(scene, K, R, t, 640, 480)
    kpts = plloc.load_model(max_keypoints=2048).extract(img).keypoints  # bf16 where supported
    d, _ = cKDTree(kpts).query(kpts, 2)
    assert (d[:, 1] < 1.0).mean() < 0.01  # 28 % before the fix, 0 % after


@pytest.mark.slow
def test_fast_cpu_paths_match_the_reference():
    """The CPU fast paths (numba NMS, numba bilinear sampling, BN folding, fused conv+ReLU,
    bf16 SDDH GEMMs) give the outputs of the plain torch ops within a tested tolerance."""
    import torch.nn.functional as F

    from plloc.models import upal as U
    from plloc.models.weights import load_network

    # DKD: the same keypoints, also on plateaus and next to the border
    for seed in range(4):
        g = torch.Generator().manual_seed(seed)
        heat = F.avg_pool2d(torch.rand(1, 1, 240, 320, generator=g), 5, 1, 2)[0] ** 4
        heat[0, 50:53, 60:63] = 0.9
        heat[0, :4, :4] = 1.0
        with torch.inference_mode():
            a, sa, _ = U.dkd(heat, 300, 3)
            b, sb, _ = U.dkd(heat, 300, 3, fast_nms=False)
        assert len(a) == len(b) == 300
        order = lambda k: np.lexsort((k[:, 1].numpy(), k[:, 0].numpy()))  # noqa: E731 (ties: any order)
        assert torch.equal(a[order(a)], b[order(b)]) and torch.equal(sa.sort().values, sb.sort().values)
    # bilinear sampling (fp32 and bf16 maps), inside, on and beyond the border
    feats = F.normalize(torch.randn(1, 32, 40, 50), dim=1).contiguous(memory_format=torch.channels_last)
    pts = torch.rand(500, 2) * torch.tensor([52.0, 42.0]) - 1.0
    for f in (feats, feats.bfloat16()):
        hwc = U._hwc(f[0])
        with torch.inference_mode():
            fast = U._bilinear_gather(hwc, 40, 50, pts)
        with torch.enable_grad():
            ref = U._bilinear_gather(hwc, 40, 50, pts)
        assert torch.allclose(fast, ref, atol=1e-6)
    # BN folding + fused conv/ReLU: equal in fp32; in bf16 no further from fp32 than before
    net, _, _ = load_network(None)
    net = net.eval()
    fused = net.fused()
    x = torch.rand(1, 3, 96, 128)
    with torch.inference_mode():
        U.FUSED_NORMALIZE = False  # the reference: torch's upsampling, concatenation, division
        try:
            ref = net.forward_dense(x)
        finally:
            U.FUSED_NORMALIZE = True
        out = fused.forward_dense(x)
        for k in ("heatmap", "features", "distance_field"):
            assert torch.allclose(getattr(ref, k).float(), getattr(out, k).float(), atol=2e-4), k
        xc = x.contiguous(memory_format=torch.channels_last)
        out_cl = fused.to(memory_format=torch.channels_last).forward_dense(xc)  # the fp32 CPU default
        assert out_cl.features.dtype == torch.float32
        assert out_cl.features.is_contiguous(memory_format=torch.channels_last)
        for k in ("heatmap", "features", "distance_field"):
            assert torch.allclose(getattr(ref, k).float(), getattr(out_cl, k).float(), atol=2e-4), k
        n_cl, f_cl = net.to(memory_format=torch.channels_last), fused.to(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            U.FUSED_NORMALIZE = False  # the eager bf16 path: no folding, torch's ops
            try:
                slow_bf = n_cl.forward_dense(xc)
            finally:
                U.FUSED_NORMALIZE = True
            fast_bf = f_cl.forward_dense(xc)  # folded BN, fused conv+ReLU, fused Fn normalisation
    for k in ("distance_field", "heatmap", "features"):
        e_slow = (getattr(slow_bf, k).float() - getattr(ref, k)).abs().flatten().quantile(0.99)
        e_fast = (getattr(fast_bf, k).float() - getattr(ref, k)).abs().flatten().quantile(0.99)
        assert e_fast <= 1.5 * e_slow + 0.02, k
    # SDDH in bf16 GEMMs: descriptors within 1e-3 cosine of fp32 GEMMs on the same map
    fmap = fast_bf.features[0]
    kp = torch.rand(200, 2) * torch.tensor([127.0, 95.0])
    with torch.inference_mode():
        d_bf = fused.descriptor_branch(fmap, kp)
        U.SDDH_BF16_GEMM = False
        try:
            d_32 = fused.descriptor_branch(fmap, kp)
        finally:
            U.SDDH_BF16_GEMM = True
    assert (d_bf * d_32).sum(1).min() > 0.995 and (d_bf * d_32).sum(1).median() > 0.999


def test_auto_precision_uses_bf16_only_on_bf16_hardware(monkeypatch, random_checkpoint):
    """Emulated bf16 (AVX-512 without BF16) is slower than fp32: 'auto' must not pick it."""
    import plloc.extractor as E

    monkeypatch.setattr(E, "cpu_has_native_bf16", lambda: False)
    assert not plloc.load_model(random_checkpoint, device="cpu").use_bf16
    if E.cpu_supports_bf16():
        with pytest.warns(UserWarning, match="emulated"):
            assert plloc.load_model(random_checkpoint, device="cpu", precision="bf16").use_bf16
        monkeypatch.setattr(E, "cpu_has_native_bf16", lambda: True)
        assert plloc.load_model(random_checkpoint, device="cpu").use_bf16
    assert not plloc.load_model(random_checkpoint, device="cpu", precision="fp32").use_bf16
