"""Eq. 17 of the paper: the weighted sum of the loss terms for one training batch.

    L = L_cb + L_pho + b1 L_data + b2 L_ali + b3 L_dy + b4 L_Ds   [+ NSFF regularisers]
                                                                  [+ the fast presets' static and grid terms]
                                                                  [+ the proposal sampler's L_prop]
                                                                  [+ the movers' depth order]
                                                                  [+ L_geo over chained flows]
"""
from __future__ import annotations

import torch

from nsff_core import losses as L
from nsff_core import rendering as vr
from nsff_core.config import LossConfig, checked_choice
from nsff_core.scene_data import Batch


def data_decay(step: int, decay_steps: int) -> float:
    """L_data's schedule: divided by 10 every `decay_steps` steps (official NSFF)."""
    return 0.1 ** (step // max(decay_steps, 1))


def _choice(cfg: LossConfig, name: str) -> str:
    return checked_choice(f"loss.{name}", getattr(cfg, name))


def ds_window(s: torch.Tensor, cfg: LossConfig) -> tuple[torch.Tensor, float]:
    """The positions and half-width L_Ds's window spans: the samples' NDC depths s [R, S] and `ds_window`, or
    with `ds_window_unit` "samples" their indices and max(1, round(ds_window * S)) samples."""
    if _choice(cfg, "ds_window_unit") == "ndc":
        return s, cfg.ds_window
    S = s.shape[-1]
    return torch.arange(S, device=s.device, dtype=s.dtype).expand_as(s), float(max(1, round(cfg.ds_window * S)))


def total_loss(out: dict[str, torch.Tensor], batch: Batch, cfg: LossConfig, step: int
               ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """out: `NSFFModel.training_pass`; returns (the loss, each weighted term for the log, detached 0-d tensors:
    no wait for the device here)."""
    dev = out["rgb"].device
    target = batch.rgb.to(dev)
    flow_valid = batch.flow_valid.to(dev)
    nb = batch.neighbour_valid.to(dev)[:, None].expand_as(flow_valid)
    terms: dict[str, torch.Tensor] = {}

    # with the blur kernel on, each render is compared through it (`rgb_*_blur`): the input is blurred
    all_blurred = _choice(cfg, "blurred_terms") == "all"

    def seen(key: str) -> torch.Tensor:  # the render a term compares with the input
        return out.get(f"{key}_blur", out[key]) if all_blurred or key == "rgb" else out[key]

    terms["cb"] = L.color_loss(seen("rgb"), target)
    # after `pho_share_step`, L_pho counts each pixel by its dynamic share sum_k W^d_k (official NSFF)
    share = out["w_dynamic"].detach().sum(-1) if step >= cfg.pho_share_step else None
    if cfg.pho_dynamic:
        terms["pho_dynamic"] = cfg.pho_dynamic * L.dynamic_color_loss(seen("rgb_dynamic"), target, share)
    if cfg.static_masked:
        terms["static"] = cfg.static_masked * L.static_color_loss(seen("rgb_static"), target, batch.moving.to(dev))
    if cfg.pho_warped:
        ref = out["warped_weights"] if _choice(cfg, "pho_weights") == "warped" else out["w_dynamic_only"][None]
        w = vr.disocclusion_weight(ref, out["disocc"])  # W_{j->i}: [J, R]
        w = w if share is None else w * share[None]
        terms["pho"] = cfg.pho_warped * L.photometric_consistency_loss(
            out["warped"], target, w, nb, per_neighbour=_choice(cfg, "pho_neighbours") == "sum")

    decay = data_decay(step, cfg.data_decay_steps)
    if cfg.flow:
        terms["geo"] = cfg.flow * decay * L.flow_loss(out["pred_pixels"], batch.uv.to(dev), batch.flow.to(dev),
                                                      flow_valid)
    if cfg.flow_chain and "chain_pixels" in out and len(out["chain_rays"]):
        on = out["chain_rays"]
        terms["geo_chain"] = cfg.flow_chain * decay * L.flow_loss(
            out["chain_pixels"].flatten(0, 1), batch.uv.to(dev)[on], batch.chain_flow.to(dev)[:, :, on].flatten(0, 1),
            batch.chain_valid.to(dev)[:, :, on].flatten(0, 1))
    dv = batch.disparity_valid.to(dev)
    if (cfg.depth or cfg.depth_moving or cfg.depth_spread) and int(dv.sum()) > 8:
        depth, prior = out[f"depth_{_choice(cfg, 'depth_of')}"][dv], batch.disparity.to(dev)[dv]  # [V]
        moving = batch.moving.to(dev)[dv].bool()
        if cfg.depth:
            terms["z"] = cfg.depth * decay * L.depth_loss(depth, prior)
        if cfg.depth_moving:
            terms["z_moving"] = cfg.depth_moving * decay * L.depth_loss_on(depth, prior, moving)
        if cfg.depth_spread and bool(moving.any()):
            target = L.prior_ndc_depth(depth, prior)
            w = (out["w_static"] + out["w_dynamic"])[dv]
            terms["z_spread"] = cfg.depth_spread * decay * L.depth_spread_loss(w[moving], out["s"][dv][moving],
                                                                                target[moving])
    if cfg.cycle:
        terms["cyc"] = cfg.cycle * L.cycle_loss(out["flow_ij"], out["flow_ji"], out["disocc"], nb)

    if cfg.canonical and "canonical" in out:
        terms["canonical"] = cfg.canonical * L.canonical_consistency_loss(
            out["canonical"], out["canonical_warped"], out["w_dynamic_only"], out["disocc"], nb)
    if cfg.depth_order:
        terms["order"] = cfg.depth_order * L.depth_order_loss(out["w_dynamic_only"], out["w_static_only"], out["s"],
                                                              batch.moving.to(dev))
    if cfg.disocclusion:
        terms["disocc"] = cfg.disocclusion * L.disocclusion_reg(out["disocc"], nb)
    if cfg.min_flow:
        terms["min_flow"] = cfg.min_flow * L.min_flow_reg(out["flow_fwd"], out["flow_bwd"])
    if cfg.spatial_smooth:
        terms["smooth_s"] = cfg.spatial_smooth * L.spatial_smooth_reg(out["flow_fwd"], out["flow_bwd"])
    if cfg.temporal_smooth:
        terms["smooth_t"] = cfg.temporal_smooth * L.temporal_smooth_reg(out["flow_fwd"], out["flow_bwd"])
    if cfg.blend_entropy:
        terms["entropy"] = cfg.blend_entropy * L.blend_entropy_reg(out["blend"])

    if cfg.plane_tv and out["space_planes"]:
        terms["tv"] = cfg.plane_tv * sum(L.plane_tv(p) for p in out["space_planes"])
    if cfg.plane_time_smooth and out["time_planes"]:
        terms["smooth_time_planes"] = cfg.plane_time_smooth * sum(L.plane_time_smoothness(p)
                                                                  for p in out["time_planes"])
    if cfg.plane_l1_time and out["time_planes"]:
        terms["l1_time"] = cfg.plane_l1_time * sum(L.plane_l1_time(p) for p in out["time_planes"])

    if "kernel_point0" in out and cfg.kernel_align:
        terms["ali"] = cfg.kernel_align * L.kernel_alignment_loss(out["kernel_point0"], out["kernel_origin0"],
                                                                  cfg.kernel_align_origin)
    if cfg.dy:
        terms["dy"] = cfg.dy * L.dynamic_suppression_loss(out["alpha_dynamic"], out["flow_fwd"], out["flow_bwd"],
                                                          cfg.dy_flow_threshold)
    if cfg.ds:
        terms["ds"] = cfg.ds * L.dynamic_static_cross_entropy(out["w_dynamic"], out["w_static"],
                                                              *ds_window(out["s"], cfg))

    if cfg.proposal and "proposal_bound" in out:
        terms["proposal"] = cfg.proposal * L.proposal_loss(out["proposal_target"], out["proposal_bound"])

    total = sum(terms.values())
    return total, {k: v.detach() for k, v in terms.items()}
