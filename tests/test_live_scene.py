"""The live player's data (nsff_core.live_scene, issue 49): a frame's block read back as written, by hand."""
from __future__ import annotations

import numpy as np
import torch

from nsff_core.live_scene import HAS_SUBJECT, _HEADER, decode_frame, encode_frame
from nsff_core.raster import grid_faces


def test_a_frame_block_reads_back_as_written():
    """A 5x4 frame with a 3x2 subject box: the depths to f16's precision, every kept-face bit, the weights to a
    255th, the box and its alpha / labels, the image exactly; every part starts 4-byte aligned (the page reads
    them in place)."""
    rng = np.random.default_rng(0)
    H, W = 4, 5
    depth = rng.uniform(1, 3, (H, W)).astype(np.float32)
    depth[0, 0] = 0.0  # unknown
    T = 2 * (H - 1) * (W - 1)
    static = torch.from_numpy(rng.random(T) > 0.5)
    moving = ~static
    image = np.full((H, W, 3), (200, 40, 90), np.uint8)
    subject = {"box": (1, 2, 3, 2), "depth": np.array([[1.5, 1.6, 1.7], [1.8, 1.9, 2.0]], np.float32),
               "alpha": np.array([[0, 0.5, 1], [1, 1, 0.25]], np.float32), "label": np.array([[0, 1, 1], [1, 2, 2]]),
               "kept": torch.tensor([True, False, False, True])}
    weight, sharp = np.linspace(0, 1, H * W).reshape(H, W), np.full((H, W), 0.5)
    data = encode_frame(depth, static, moving, weight, sharp, image, subject)
    assert len(data) % 4 == 0
    magic, w, h, flags, png = _HEADER.unpack_from(data)
    assert (magic, w, h, flags) == (b"BTL1", W, H, HAS_SUBJECT) and png > 0
    # header 20 + depth 40 + two bit sets (24 bits: 3 bytes, padded to 4) + weight and sharpness 20 each + box 16
    # + depth 12 + alpha 6 -> 8 + labels 6 -> 8 + 4 bits -> 4, then the PNG padded
    assert len(data) == 20 + 40 + 4 + 4 + 20 + 20 + 16 + 12 + 8 + 8 + 4 + png + (-png % 4)
    out = decode_frame(data)
    assert np.allclose(out["depth"], depth, rtol=1e-3) and out["depth"][0, 0] == 0
    assert np.array_equal(out["static"], static.numpy()) and np.array_equal(out["moving"], moving.numpy())
    assert np.abs(out["weight"] - weight).max() <= 0.5 / 255 + 1e-6 and np.allclose(out["sharp"], 128 / 255)
    s = out["subject"]
    assert s["box"] == (1, 2, 3, 2) and np.allclose(s["depth"], subject["depth"], rtol=1e-3)
    assert np.allclose(s["alpha"], [[0, 128 / 255, 1], [1, 1, 64 / 255]])
    assert np.array_equal(s["label"], subject["label"]) and s["kept"].tolist() == [True, False, False, True]
    assert np.array_equal(out["image"], image)
    without = decode_frame(encode_frame(depth, static, moving, weight, sharp, image))
    assert without["subject"] is None and np.array_equal(without["static"], static.numpy())


def test_the_kept_bits_number_the_grid_faces_as_the_mesh_does():
    """Bit k is `grid_faces`' face k: on a 3x3 grid, face 0 is (0, 1, 3), face 4 (the first second-kind) (1, 4, 3)."""
    faces = grid_faces(3, 3)
    assert faces[0].tolist() == [0, 1, 3] and faces[4].tolist() == [1, 4, 3] and len(faces) == 8
