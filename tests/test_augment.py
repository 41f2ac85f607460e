"""Random-shift augmentation: training sampler only, uint8 shapes kept, one shift per sample's history,
a pure function of (seed, step), the same across DDP shards; bad settings name the key."""

from __future__ import annotations

import numpy as np
import pytest

from baku.config import ConfigError, apply_overrides, preset
from baku.data.augment import draw_shifts, random_shift
from baku.data.sampler import WindowSampler
from baku.data.store import DatasetWriter, Episode, EpisodeStore

SIZE = 16


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Frames whose pixel (y, x) of channel 0 is 10 * y + x and channel 1 the step: a shift is readable."""
    root = tmp_path_factory.mktemp("aug") / "data"
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    with DatasetWriter(root) as w:
        for e in range(4):
            T = 12
            img = np.zeros((T, SIZE, SIZE, 3), np.uint8)
            img[..., 0] = 10 * yy + xx
            img[..., 1] = np.arange(T)[:, None, None]
            img[..., 2] = e
            w.add(Episode(actions=np.zeros((T, 2), np.float32), instruction=f"task {e % 2}", task=f"t{e % 2}",
                          images={"a": img, "b": img.copy()}))
    return EpisodeStore(root)


def _sampler(store, **kw):
    return WindowSampler(store, history=3, chunk=2, seed=7, **kw)


def test_shift_moves_the_image_by_the_drawn_offset_and_keeps_uint8():
    base = np.zeros((1, 2, 1, SIZE, SIZE, 3), np.uint8)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    base[..., 0] = 10 * yy + xx
    out = random_shift(base, np.array([[[4, 4]]]), pad=4)  # (pad, pad) is the identity
    np.testing.assert_array_equal(out, base)
    out = random_shift(base, np.array([[[6, 1]]]), pad=4)  # 2 down, 3 left in the padded frame
    assert out.dtype == np.uint8 and out.shape == base.shape
    assert out[0, 0, 0, 0, 5, 0] == 10 * 2 + (5 - 3)
    assert out[0, 0, 0, 0, 0, 0] == 10 * 2 + 0  # edge padding repeats the border column


def test_training_batches_are_shifted_consistently_across_history(store):
    plain = _sampler(store).batch(5, 8)
    aug = _sampler(store, augment="shift", augment_pad=3).batch(5, 8)
    assert aug.images.shape == plain.images.shape and aug.images.dtype == np.uint8
    np.testing.assert_array_equal(aug.actions, plain.actions)  # the same windows, only pixels move
    assert not np.array_equal(aug.images, plain.images)
    # one shift per (sample, camera): the pixel-value offset is the same at every history step
    diff = aug.images[..., 0].astype(int) - plain.images[..., 0].astype(int)
    centre = diff[:, :, :, SIZE // 2, SIZE // 2]  # [B, T, V]
    assert (centre == centre[:, :1]).all()
    np.testing.assert_array_equal(aug.images[..., 1], plain.images[..., 1])  # step channel is constant per frame


def test_augmentation_is_a_function_of_seed_and_step_and_ddp_shards_agree(store):
    s = _sampler(store, augment="shift", augment_pad=3)
    a, b = s.batch(9, 8), s.batch(9, 8)
    np.testing.assert_array_equal(a.images, b.images)
    assert not np.array_equal(a.images, s.batch(10, 8).images)
    halves = [s.batch(9, 8, rank=r, world=2).images for r in range(2)]
    np.testing.assert_array_equal(np.concatenate(halves), a.images)


def test_validation_sampler_of_a_run_is_not_augmented(tmp_path, store):
    from baku.train.build import build

    cfg = apply_overrides(preset("tiny"), [f"data.path={store.root}", "data.augment=shift", "data.augment_pad=2",
                                           "data.val_fraction=0.5"])
    built = build(cfg, embed_text=False)
    assert built.train_sampler.augment == "shift" and built.train_sampler.augment_pad == 2
    assert built.val_sampler is not None and built.val_sampler.augment == "none"


def test_draw_shifts_range():
    s = draw_shifts(np.random.default_rng(0), 500, 2, 4)
    assert s.min() == 0 and s.max() == 8 and s.shape == (500, 2, 2)


@pytest.mark.parametrize("override, key", [("data.augment_pad=-1", "data.augment_pad"),
                                           ("data.augment=crop", "data.augment"),
                                           ("train.warmup_steps=700000", "train.warmup_steps")])
def test_bad_settings_name_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        apply_overrides(preset("metaworld"), ["data.augment=shift", override])


def test_pad_too_large_for_the_image():
    with pytest.raises(ConfigError, match="data.augment_pad=42"):
        apply_overrides(preset("metaworld"), ["data.augment=shift", "data.augment_pad=42"])
