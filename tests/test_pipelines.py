"""Diagnostics under pipelines/dev/ that docs/experiments.md relies on."""

import pytest

import plloc

from .conftest import shared_path


def test_descriptor_cosine_to_teacher():
    from pipelines.dev import evaluate_cosine as ec

    image = shared_path("train", "bsds500", "test", "100007.jpg")  # held out of training
    teacher = plloc.load_model(shared_path("teachers", "aliked-n32.pth"), device="cpu", precision="fp32")
    model = plloc.load_model(device="cpu", precision="fp32")
    ((self_cos,), (c,)) = ec.median_cosines([teacher, model], teacher, [image], None, 256)
    # a network against itself: the same keypoints, the same descriptors
    assert self_cos == pytest.approx(1.0, abs=1e-5)
    # the distilled student follows its teacher, but not exactly (0.8 on the held-out images)
    assert 0.5 < c < 0.97
