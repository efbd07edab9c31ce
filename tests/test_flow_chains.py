"""Chained optical flow against tracks worked out by hand."""
import torch

from nsff_core.flow_chains import chain_flows


def _pixels(*cols_rows):
    return torch.tensor(cols_rows, dtype=torch.float32) + 0.5


def test_a_constant_translation_chains_to_k_times_itself():
    N, H, W = 5, 6, 20
    flow = torch.tensor([3.0, -1.0]).expand(N, H, W, 2).clone()
    valid = torch.ones(N, H, W, dtype=torch.bool)
    uv = _pixels((2, 4), (2, 1), (2, 2))
    chain, ok = chain_flows(flow, valid, 0, uv, step=1, frames=3)
    assert chain.shape == (2, 3, 2) and ok.shape == (2, 3)
    assert torch.allclose(chain[0], torch.tensor([6.0, -2.0]).expand(3, 2))
    assert torch.allclose(chain[1], torch.tensor([9.0, -3.0]).expand(3, 2))
    # (col 2, row 4): at u = 2.5 + 9, v = 4.5 - 3 after three frames, inside the image
    assert ok[1, 0]
    # row 1 (v = 1.5) leaves the image upwards after two frames (1.5 - 2 < 0); row 2 after three
    assert not ok[0, 1] and ok[0, 2] and not ok[1, 2]
    # frame 3 has no frame 5 to reach in two steps; frame 2 reaches frame 4 in two, not frame 5 in three
    assert not chain_flows(flow, valid, 3, uv, 1, 2)[1].any()
    ok2 = chain_flows(flow, valid, 2, uv, 1, 3)[1]
    assert ok2[0, 0] and not ok2[1].any()


def test_a_linear_flow_field_is_read_where_the_track_has_got_to():
    # forward flow u -> a u along x (bilinear reads a linear field exactly): after k frames u_k = (1 + a)^k u
    N, H, W, a = 4, 3, 40, 0.1
    u = torch.arange(W, dtype=torch.float32) + 0.5
    flow = torch.zeros(N, H, W, 2)
    flow[..., 0] = a * u
    chain, ok = chain_flows(flow, torch.ones(N, H, W, dtype=torch.bool), 0, _pixels((10, 1)), step=1, frames=3)
    # u = 10.5 -> 11.55 -> 12.705 -> 13.9755, far from the image's right edge
    assert torch.allclose(chain[0, 0], torch.tensor([(1 + a) ** 2 * 10.5 - 10.5, 0.0]), atol=1e-4)
    assert torch.allclose(chain[1, 0], torch.tensor([(1 + a) ** 3 * 10.5 - 10.5, 0.0]), atol=1e-4)
    assert ok.all()


def test_a_track_through_an_inconsistent_flow_is_invalid_and_the_backward_chain_runs_down_the_frames():
    N, H, W = 4, 4, 10
    flow = torch.tensor([-1.0, 0.0]).expand(N, H, W, 2).clone()  # backward: one pixel left a frame
    valid = torch.ones(N, H, W, dtype=torch.bool)
    valid[2, 1, 5] = False  # frame 2's flow at (col 5, row 1) is not consistent
    uv = _pixels((6, 1), (7, 1), (6, 2))
    chain, ok = chain_flows(flow, valid, 3, uv, step=-1, frames=2)
    assert torch.allclose(chain[0], torch.tensor([-2.0, 0.0]).expand(3, 2))
    # frame 3's pixel at col 6 lands on frame 2's col 5 and follows its flow there: invalid; col 7 does not
    assert ok[0].tolist() == [False, True, True]
    # frames 0 and 1 have no frame two before them
    assert not chain_flows(flow, valid, 1, uv, -1, 2)[1].any() and not chain_flows(flow, valid, 0, uv, -1, 2)[1].any()
