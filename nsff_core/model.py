"""NSFF-RFCT: the static and dynamic fields, the optional blur kernel, and the ray passes they run.

`training_pass` computes, for one batch, everything the losses of `objective.py` need; `render_rays` is the
inference pass (blended, static-only, dynamic-only, depth); `render_mode` renders one of them with early ray
termination (what novel views use); `sample_rays` returns the raw samples that fractional-time splatting moves.
"""
from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass

import torch
from torch import nn

from nsff_core import rendering as vr
from nsff_core.blur_kernel import DeformableSparseKernel, blur_composite
from nsff_core.config import ModelConfig, checked_choice
from nsff_core.encodings import FramePlaneEncoding, PlaneEncoding
from nsff_core.fields import DynamicOutput, ProposalField, StaticField, StaticOutput, dynamic_field
from nsff_core.rays import NDCRays, camera_rays, ndc_to_world, project, stratified_depths, to_ndc
from nsff_core.sampling import bin_points, bin_weights, outer_bound, sample_histogram, sample_intervals
from nsff_core.scene_data import Batch, SceneMeta


@dataclass
class RaySamples:
    """The samples of R rays: NDC points and what both fields say there."""

    s: torch.Tensor  # [R, S] NDC ray parameter in [0, 1]
    points: torch.Tensor  # [R, S, 3] NDC
    delta: torch.Tensor  # [R, S]
    static: StaticOutput
    dynamic: DynamicOutput
    alpha_static: torch.Tensor  # [R, S] the static field's own opacity
    alpha_dynamic: torch.Tensor  # [R, S] the dynamic field's own opacity
    histogram: tuple[torch.Tensor, torch.Tensor] | None = None  # the proposal's edges [R, B + 1], weights [R, B]


class NSFFModel(nn.Module):
    def __init__(self, cfg: ModelConfig, meta: SceneMeta):
        super().__init__()
        checked_choice("model.density_activation", cfg.density_activation)
        if cfg.proposal.bins == 1 or cfg.proposal.bins < 0 or not 0 < cfg.proposal.importance <= 1:
            raise ValueError(f"model.proposal needs bins 0 (off) or at least 2, and importance in (0, 1]; got bins "
                             f"{cfg.proposal.bins}, importance {cfg.proposal.importance}")
        self.cfg = cfg
        self.meta = meta
        self.static = StaticField(cfg.static, cfg.density_activation)
        self.dynamic = dynamic_field(cfg.dynamic, cfg.density_activation)
        self.kernel = DeformableSparseKernel(len(meta.names), cfg.kernel) if cfg.kernel.enabled else None
        self.proposal = ProposalField(cfg.proposal) if cfg.proposal.bins > 0 else None
        self.register_buffer("c2w", torch.tensor(meta.c2w, dtype=torch.float32), persistent=False)
        self.register_buffer("field_times", torch.tensor(SceneMeta.field_time(meta.times), dtype=torch.float32),
                             persistent=False)
        self.amp = False
        self.step = 0  # the training step the weights are at (training_pass and load_trained_model set it)

    def compile_fields(self) -> None:
        """Compile the three fields in place (`torch.compile`). The eager fields stay the reference the
        compiled ones are tested against; parameter names do not change, so checkpoints load either way."""
        for field in (self.static, self.dynamic, self.proposal):
            if field is not None:
                field.compile()

    # -- field queries -------------------------------------------------------------------------------------

    def _autocast(self, device: torch.device):
        if not self.amp:
            return nullcontext()
        # bf16 on both CPU and CUDA: fp16 would need loss scaling for the small flow / disocclusion terms
        return torch.autocast(device.type, dtype=torch.bfloat16)

    def query_dynamic(self, x: torch.Tensor, t: torch.Tensor, d: torch.Tensor, noise: float) -> DynamicOutput:
        """x: [R, S, 3]; t: [R] or scalar field time; d: [R, 3] view directions -> outputs [R, S, ...], float32."""
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device).expand(x.shape[0])
        with self._autocast(x.device):
            out = self.dynamic(x, t[:, None].expand(x.shape[:2]), d[:, None].expand_as(x), noise)
        return DynamicOutput(**{k: None if v is None else v.float() for k, v in vars(out).items()})

    def query_static(self, x: torch.Tensor, d: torch.Tensor, noise: float) -> StaticOutput:
        with self._autocast(x.device):
            out = self.static(x, d[:, None].expand_as(x), noise)
        return StaticOutput(*(v.float() for v in vars(out).values()))

    @property
    def render_samples(self) -> int:
        """Samples per ray at inference: `render_samples`, or the training count where that is 0."""
        return self.cfg.render_samples or self.cfg.samples

    def ray_depths(self, rays: NDCRays, t: torch.Tensor | float, n: int, perturb: bool
                   ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
        """Where R rays are sampled: n sorted NDC depths s [R, n], and the proposal's histogram (edges
        [R, B + 1], weights [R, B]) they were drawn from; stratified depths and None without a proposal.
        Before `proposal.start_step` (`self.step`: the step being trained, or the one the weights are at) the
        depths are stratified, as the fields were trained, and the histogram is still returned for L_prop."""
        o, d = rays.origins, rays.directions
        if self.proposal is None:
            return stratified_depths(o.shape[0], n, perturb, device=o.device), None
        pc = self.cfg.proposal
        edges, p = bin_points(o.shape[0], pc.bins, perturb, device=o.device)
        t = torch.as_tensor(t, dtype=o.dtype, device=o.device).expand(o.shape[0])
        with self._autocast(o.device):
            sigma = self.proposal(o[:, None] + p[..., None] * d[:, None], t[:, None].expand_as(p)).float()
        weights = bin_weights(sigma, edges, d.norm(dim=-1, keepdim=True))
        if self.step < pc.start_step:
            return stratified_depths(o.shape[0], n, perturb, device=o.device), (edges, weights)
        k = min(max(round(pc.importance * n), 1), n)
        s = sample_histogram(edges, weights, k, perturb, pc.padding)
        if k < n:  # the rest stratified, so the fields stay trained everywhere
            s = torch.sort(torch.cat([s, stratified_depths(o.shape[0], n - k, perturb, device=o.device)], -1), -1)[0]
        return s, (edges, weights)

    def sample_rays(self, rays: NDCRays, t: torch.Tensor | float, perturb: bool, noise: float = 0.0,
                    samples: int = 0, depths: torch.Tensor | None = None) -> RaySamples:
        """Both fields along R NDC rays at field time t ([R] or scalar), at `samples` per ray (0: the training
        count), or at given depths [R, S]."""
        o, d = rays.origins, rays.directions
        s, histogram = (depths, None) if depths is not None else \
            self.ray_depths(rays, t, samples or self.cfg.samples, perturb)
        x = o[:, None] + s[..., None] * d[:, None]
        delta = vr.sample_deltas(s, d)
        st = self.query_static(x, rays.viewdirs, noise)
        dy = self.query_dynamic(x, t, rays.viewdirs, noise)
        return RaySamples(s, x, delta, st, dy, vr.alpha_from_density(st.sigma, delta),
                          vr.alpha_from_density(dy.sigma, delta), histogram)

    def ndc_rays(self, c2w: torch.Tensor, uv: torch.Tensor, fx, fy, cx, cy, origin_offset=None) -> NDCRays:
        """Rays of a normalised camera c2w: [4, 4] (or [R, 4, 4]) through uv: [R, 2], in NDC."""
        o, d = camera_rays(c2w, fx, fy, cx, cy, uv, origin_offset)
        o_ndc, d_ndc = to_ndc(o, d, self.meta.ndc)
        # view directions are world directions: the NDC direction also depends on the ray's origin
        return NDCRays(o_ndc, d_ndc, d / d.norm(dim=-1, keepdim=True))

    # -- inference -----------------------------------------------------------------------------------------

    def render_rays(self, rays: NDCRays, t: float) -> dict[str, torch.Tensor]:
        """Render R rays at field time t: rgb (blended), rgb_static, rgb_dynamic [R, 3]; depth (expected NDC
        ray parameter of the blended render), depth_static [R]."""
        rs = self.sample_rays(rays, t, perturb=False, samples=self.render_samples)
        rgb, w_st, w_dy = vr.blended_composite(rs.alpha_static, rs.static.rgb, rs.alpha_dynamic, rs.dynamic.rgb,
                                               rs.static.blend)
        rgb_st, w_so = vr.composite(rs.alpha_static, rs.static.rgb)
        rgb_dy, _ = vr.composite(rs.alpha_dynamic, rs.dynamic.rgb)
        return {"rgb": rgb, "rgb_static": rgb_st, "rgb_dynamic": rgb_dy,
                "depth": vr.expected_value(w_st + w_dy, rs.s), "depth_static": vr.expected_value(w_so, rs.s)}

    @torch.no_grad()
    def render_mode(self, rays: NDCRays, t: float, mode: str = "full", t_min: float = 1e-4,
                    layers: float | None = None) -> dict[str, torch.Tensor]:
        """Render R rays at field time t for one output: rgb [R, 3] and depth [R] (expected NDC ray parameter)
        of the blended render (full) or of the static or dynamic field alone, querying only the fields it shows.

        Early ray termination: samples are evaluated front to back in pieces of 4, 4, 8, 16, ... and a ray
        leaves once its transmittance is below t_min, so what is left out weighs less than t_min: the result
        is render_rays' to within t_min (most rays of a trained scene are opaque after a few samples).

        layers: a surface band (NDC) to also return each layer the render composites (full: the static and the
        dynamic one; static / dynamic: that one) as `{layer}_rgb` [R, 3] (its premultiplied colour, the two
        summing to rgb), `{layer}_opacity` [R] and `{layer}_s` [R] (its surface, `rendering.surface_depth`): what
        a textured render recolours (`sources.ViewTexture`), and `s` [R], the surface of the whole render.
        """
        if mode not in ("full", "static", "dynamic"):
            raise ValueError(f"render_mode draws full, static or dynamic, not {mode!r}")
        R, S, dev = rays.origins.shape[0], self.render_samples, rays.origins.device
        s, _ = self.ray_depths(rays, t, S, perturb=False)
        delta = vr.sample_deltas(s, rays.directions)
        rgb, depth = torch.zeros(R, 3, device=dev), torch.zeros(R, device=dev)
        names = () if layers is None else {"full": ("static", "dynamic")}.get(mode, (mode,))
        weights = {n: torch.zeros(R, S, device=dev) for n in names}
        colours = {n: torch.zeros(R, 3, device=dev) for n in names}
        T = torch.ones(R, device=dev)
        alive = torch.arange(R, device=dev)
        lo, size = 0, 4
        while lo < S and alive.numel():
            hi = min(lo + size, S)
            o, d, vd = rays.origins[alive], rays.directions[alive], rays.viewdirs[alive]
            sk = s[alive, lo:hi]
            x = o[:, None] + sk[..., None] * d[:, None]
            dk = delta[alive, lo:hi]
            terms = {}
            if mode != "dynamic":
                st = self.query_static(x, vd, 0.0)
                terms.update(alpha_static=vr.alpha_from_density(st.sigma, dk), rgb_static=st.rgb, blend=st.blend)
            if mode != "static":
                dy = self.query_dynamic(x, t, vd, 0.0)
                terms.update(alpha_dynamic=vr.alpha_from_density(dy.sigma, dk), rgb_dynamic=dy.rgb)
            opacity, emission, depth_weight = vr.sample_terms(mode, **terms)
            Tk, T_out = vr.piece_transmittance(T[alive], opacity)
            rgb[alive] += (Tk[..., None] * emission).sum(-2)
            depth[alive] += (Tk * depth_weight * sk).sum(-1)
            if names:
                parts = (vr.blended_alphas(terms["alpha_static"], terms["alpha_dynamic"], terms["blend"])
                         if mode == "full" else (terms[f"alpha_{mode}"],))
                for n, a in zip(names, parts):
                    w = Tk * a
                    weights[n][alive, lo:hi] = w
                    colours[n][alive] += (w[..., None] * terms[f"rgb_{n}"]).sum(-2)
            T[alive] = T_out
            alive = alive[T_out > t_min]
            lo = hi
            size = max(4, lo)  # pieces of 4, 4, 8, 16, ...: most rays end in the first
        out = {"rgb": rgb, "depth": depth}
        if names:
            out["s"] = vr.surface_depth(sum(weights.values()), s, layers)
        for n in names:
            out.update({f"{n}_rgb": colours[n], f"{n}_opacity": weights[n].sum(-1),
                        f"{n}_s": vr.surface_depth(weights[n], s, layers),
                        f"{n}_spread": vr.weight_spread(weights[n], s)})
        return out

    # -- training ------------------------------------------------------------------------------------------

    def _pixels_in_frame(self, x: torch.Tensor, j: int) -> torch.Tensor:
        """NDC points [R, 3] -> where frame j's pose and its own camera (a rig's frames differ) see them, [R, 2]."""
        k = self.meta.frame_intrinsics[j]
        return project(ndc_to_world(x, self.meta.ndc), self.c2w[j], k.fx, k.fy, k.cx, k.cy)[0]

    def _chain_pixels(self, i: int, X: torch.Tensor, viewdirs: torch.Tensor, noise: float, K: int) -> torch.Tensor:
        """Frame i's ray points X [R, 3] (NDC, where the dynamic-only render lies) carried by the dynamic field's scene
        flows, one frame at a time, to frames i -+ k, and projected there: [2, K-1, R, 2] pixels for k = 2..K (the
        backward track first). Frames past the clip's ends are clamped; the chained flows' validity masks them."""
        N, R = len(self.meta.names), X.shape[0]
        clamp = lambda f: min(max(f, 0), N - 1)  # noqa: E731
        x, px = torch.cat([X, X]), []  # [2R, 3]: the backward track's points, then the forward one's
        for k in range(1, K + 1):
            t = torch.cat([self.field_times[clamp(i - k + 1)].expand(R), self.field_times[clamp(i + k - 1)].expand(R)])
            # each flow read at the track's point with its gradient stopped: through a 4D MLP's high frequencies
            # the Jacobians' product along the track blows up, and the flows everywhere with it
            out = self.query_dynamic(x.detach()[:, None], t, torch.cat([viewdirs, viewdirs]), noise)
            x = x + torch.cat([out.flow_bwd[:R, 0], out.flow_fwd[R:, 0]])
            if k >= 2:
                px.append(torch.stack([self._pixels_in_frame(x[h * R:(h + 1) * R], j)
                                       for h, j in enumerate((clamp(i - k), clamp(i + k)))]))
        return torch.stack(px, 1)  # [2, K-1, R, 2]

    def training_pass(self, batch: Batch, step: int) -> dict[str, torch.Tensor]:
        """Everything eq. 17's terms need for one batch of rays from frame i (see `objective.total_loss`)."""
        self.step = step
        dev = self.c2w.device
        i, N = batch.frame, len(self.meta.names)
        cam = self.meta.frame_intrinsics
        uv = batch.uv.to(dev)
        noise = self.cfg.sigma_noise
        rays = self.ndc_rays(self.c2w[i], uv, cam[i].fx, cam[i].fy, cam[i].cx, cam[i].cy)
        rs = self.sample_rays(rays, self.field_times[i], perturb=True, noise=noise)
        dy = rs.dynamic
        rgb, w_st, w_dy = vr.blended_composite(rs.alpha_static, rs.static.rgb, rs.alpha_dynamic, dy.rgb,
                                               rs.static.blend)
        rgb_dy, w_dyo = vr.composite(rs.alpha_dynamic, dy.rgb)
        rgb_so, w_so = vr.composite(rs.alpha_static, rs.static.rgb)
        out = {"rgb": rgb, "rgb_static": rgb_so, "w_static": w_st, "w_static_only": w_so,
               "w_dynamic": w_dy, "s": rs.s, "alpha_dynamic": rs.alpha_dynamic, "rgb_dynamic": rgb_dy,
               "depth_dynamic": vr.expected_value(w_dyo, rs.s), "depth_blended": vr.expected_value(w_st + w_dy, rs.s),
               "flow_fwd": dy.flow_fwd, "flow_bwd": dy.flow_bwd, "blend": rs.static.blend}
        if rs.histogram is not None:
            # the proposal must bound both renders it samples for: the blended one and the static field's
            # own (the background behind a mover, which the static-only render shows)
            out.update(proposal_target=torch.maximum(w_st + w_dy, w_so),
                       proposal_bound=outer_bound(*rs.histogram, sample_intervals(rs.s)))

        # Neighbours j = i-1, i+1 (clamped at the clip's ends; the batch's validity masks those terms out).
        warped, warped_w, pred_px, back, flows, disocc, canon = [], [], [], [], [], [], []
        neighbours = ((max(i - 1, 0), dy.flow_bwd, dy.disocc_bwd, "flow_fwd"),
                      (min(i + 1, N - 1), dy.flow_fwd, dy.disocc_fwd, "flow_bwd"))
        for j, f_ij, p_ij, back_flow in neighbours:
            xj = rs.points + f_ij
            wj = self.query_dynamic(xj, self.field_times[j], rays.viewdirs, noise)
            rgb_j, w_j = vr.warped_composite(vr.alpha_from_density(wj.sigma, rs.delta), wj.rgb)
            warped.append(rgb_j)
            warped_w.append(w_j)
            back.append(getattr(wj, back_flow))  # f_{j->i} at the warped points
            if wj.canonical is not None:  # the tie to the canonical space moves the deformation, not the flow
                # (differentiated into f_ij too, it pulled the flows to a deformation that had not learnt the
                # motion yet, and the deformed field died: docs/subject.md)
                tj = self.field_times[j].expand(xj.shape[:2])
                with self._autocast(xj.device):
                    canon.append(self.dynamic.canonical_of(rs.points + f_ij.detach(), tj).float())
            flows.append(f_ij)
            disocc.append(p_ij)
            pred_px.append(vr.ray_points_to_pixels(w_dyo, xj, lambda X, j=j: self._pixels_in_frame(X, j)))
        out.update(warped=torch.stack(warped), warped_weights=torch.stack(warped_w), pred_pixels=torch.stack(pred_px),
                   flow_ij=torch.stack(flows), flow_ji=torch.stack(back), disocc=torch.stack(disocc),
                   w_dynamic_only=w_dyo)
        if dy.canonical is not None:
            out.update(canonical=dy.canonical, canonical_warped=torch.stack(canon))
        if batch.chain_flow is not None:  # the movers' rays only: elsewhere the dynamic field is empty
            on = torch.nonzero(batch.moving.to(dev)).squeeze(1)
            X = vr.opacity_normalised(w_dyo[on], rs.points[on])
            out.update(chain_rays=on, chain_pixels=self._chain_pixels(i, X, rays.viewdirs[on], noise,
                                                                      batch.chain_flow.shape[1] + 1))

        out.update(self._grid_planes())
        if self.kernel is not None and step >= self.cfg.kernel.start_step:
            out.update(self._kernel_pass(i, uv, noise, rs.s if self.proposal is not None else None))
        return out

    def _grid_planes(self) -> dict[str, list[torch.Tensor]]:
        """The plane encodings' parameters, for K-planes' regularisers: space planes of both fields, the
        dynamic field's space-time planes (empty lists for frequency-encoded fields)."""
        space, time = [], []
        for enc in (getattr(self.static, "encoder", None), getattr(self.dynamic, "encoder", None)):
            if isinstance(enc, (PlaneEncoding, FramePlaneEncoding)):  # any field may be swapped for another
                space += enc.space_planes()
                time += enc.time_planes()
        return {"space_planes": space, "time_planes": time}

    def _kernel_pass(self, i: int, uv: torch.Tensor, noise: float, depths: torch.Tensor | None
                     ) -> dict[str, torch.Tensor]:
        """The blurred colour of each pixel from N kernel rays (design note section 4). depths: [R, S] the
        pixel's own sample depths, which its kernel rays (a few pixels apart) then share, or None: each kernel
        ray is sampled on its own."""
        intr = self.meta.frame_intrinsics[i]
        kr = self.kernel(torch.full((uv.shape[0],), i, device=uv.device), uv, intr.width, intr.height)
        R, K = kr.weights.shape
        rays = self.ndc_rays(self.c2w[i], (uv[:, None] + kr.pixel_offsets).reshape(-1, 2),
                             intr.fx, intr.fy, intr.cx, intr.cy, kr.origin_offsets.reshape(-1, 2))
        if depths is not None:
            depths = depths.repeat_interleave(K, 0)
        rs = self.sample_rays(rays, self.field_times[i], perturb=True, noise=noise, depths=depths)
        rgb, _, _ = vr.blended_composite(rs.alpha_static, rs.static.rgb, rs.alpha_dynamic, rs.dynamic.rgb,
                                         rs.static.blend)
        blur = lambda c: blur_composite(c.reshape(R, K, 3), kr.weights)  # noqa: E731
        # every term that compares a render with the (blurred) input sees the blurred colour (design note §4)
        return {"rgb_blur": blur(rgb), "rgb_dynamic_blur": blur(vr.composite(rs.alpha_dynamic, rs.dynamic.rgb)[0]),
                "rgb_static_blur": blur(vr.composite(rs.alpha_static, rs.static.rgb)[0]),
                "kernel_point0": kr.point_offset_0, "kernel_origin0": kr.origin_offset_0}
