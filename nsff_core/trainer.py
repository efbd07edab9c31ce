"""Training a run: the optimisation loop, its log, previews, checkpoints and exact resume.

Run folder:
    config.json              the full Config (preset + overrides)
    run.json                 the scene it trains on, the device, when it started, the frames held out of training
                             and, once training ends, their scores ("quality", `evaluation.score_held_out`)
    log.jsonl                one line per `log_every` steps: step, loss, each weighted term, PSNR, lr, time
    previews/step_NNNNNNN.png, previews/latest.png   small renders of a training view
    checkpoints/step_NNNNNNN.pt                       the newest `keep_checkpoints` checkpoints
    sources/                 once training ends: the frames, their rendered depth and blur, that textured renders
                             draw their colour from (`sources`)
A run resumes from its newest checkpoint with the same step, optimiser and random state, so it continues
as if it had never stopped. SIGTERM (and SIGINT) write a checkpoint before the process exits.
"""
from __future__ import annotations

import hashlib
import json
import math
import random
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from nsff_core.checkpoints import latest_checkpoint, load_checkpoint, save_checkpoint
from nsff_core.config import Config, resolve_schedule
from nsff_core.files import read_json, write_json
from nsff_core.images import write_rgb
from nsff_core.model import NSFFModel
from nsff_core.novel_views import pick_device, render_image
from nsff_core.objective import total_loss
from nsff_core.precision import use_bf16
from nsff_core.progress import Progress, silent
from nsff_core.scene_data import SceneData, SceneMeta


class RunError(RuntimeError):
    """A run folder that cannot be started or resumed as asked; the message says what to do."""


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    stopped: str  # "done", "time", "signal" (SIGTERM / SIGINT), "stopped" (request_stop)
    checkpoint: Path
    quality: dict | None = None  # the held-out frames' scores (None: none held out, or stopped by a signal)
    render_s_per_megapixel: float | None = None  # a textured shot's cost here (`evaluation.render_rate`)


def parameter_groups(model: NSFFModel, base_lr: float) -> list[dict]:
    """The optimiser's parameter groups, each with its `lr_scale` on the run's schedule: a deformed dynamic
    field's motion MLP (`deform.lr_scale`: an MLP's rate beside its grid's), each field whose `lr_scale` is not
    1, the blur kernel (its own rate `kernel.lr`: Deblur-NeRF's, not the grids'); the rest in the first group."""
    parts = [(m.motion_parameters(), m.cfg.deform.lr_scale) for m in (model.dynamic,) if hasattr(m, "motion_parameters")]
    parts += [(list(f.parameters()), f.cfg.lr_scale) for f in (model.static, model.dynamic)]
    if model.kernel is not None:
        parts.append((list(model.kernel.parameters()), model.kernel.cfg.lr / base_lr))
    groups, rest = [], {id(p): p for p in model.parameters()}
    for params, scale in parts:
        params = [p for p in params if id(p) in rest]  # a parameter belongs to the first part that names it
        if scale != 1.0 and params:
            groups.append({"params": params, "lr_scale": scale})
            for p in params:
                rest.pop(id(p))
    return [{"params": list(rest.values())}, *groups]


def learning_rate(step: int, cfg: Config) -> float:
    """Exponential decay from lr to lr_final over the run's steps (the paper: 5e-4 -> 8e-5)."""
    frac = min(step / max(cfg.train.steps, 1), 1.0)
    return cfg.train.lr * (cfg.train.lr_final / cfg.train.lr) ** frac


def _rng_state(generator: torch.Generator) -> dict:
    s = {"torch": torch.get_rng_state(), "batch": generator.get_state(), "numpy": np.random.get_state(),
         "python": random.getstate()}
    if torch.cuda.is_available():
        s["cuda"] = torch.cuda.get_rng_state_all()
    return s


def _set_rng_state(s: dict, generator: torch.Generator) -> None:
    torch.set_rng_state(s["torch"])
    generator.set_state(s["batch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


PREVIEW_LATEST = "previews/latest.png"  # the newest preview, in the run folder


def scene_fingerprint(scene_dir: str | Path) -> str | None:
    """SHA-256 of a prepared scene's transforms.json (its cameras, times and file list): the same scene in
    another folder has the same one."""
    p = Path(scene_dir) / "transforms.json"
    return hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None


class Trainer:
    """Create a run (`resume=False`, the folder must be new or empty) or reopen one (`resume=True`)."""

    def __init__(self, scene_dir: str | Path, run_dir: str | Path, cfg: Config | None = None, *,
                 resume: bool = False, device: str = "auto", progress: Progress = silent):
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.device = pick_device(device)
        ckpt = latest_checkpoint(self.run_dir) if resume else None
        if resume:
            if not (self.run_dir / "config.json").exists():
                raise RunError(f"{self.run_dir} is not a run (no config.json); start it without --resume")
            self.cfg = Config.load(self.run_dir / "config.json")
            run = read_json(self.run_dir / "run.json")
            trained_on = run["scene"]
            # the same scene elsewhere (a worker's copy of it on another host) is the same: its transforms.json
            moved = scene_dir is not None and Path(scene_dir).resolve() != Path(trained_on).resolve()
            if moved and run.get("scene_sha256") != scene_fingerprint(scene_dir):
                raise RunError(f"{self.run_dir} was trained on {trained_on}, not {scene_dir}: resume it on its own "
                               "scene, or start a new run for this one")
            scene_dir = scene_dir if moved else trained_on
        else:
            if self.run_dir.exists() and any(self.run_dir.iterdir()):
                raise RunError(f"{self.run_dir} already holds a run; pass --resume to continue it, or choose "
                               "a new --out (runs are never overwritten)")
            if cfg is None:
                raise RunError("a new run needs a config (a preset)")
            self.cfg = cfg
        self.scene_dir = Path(scene_dir)
        self.data = SceneData(self.scene_dir, self.cfg.loss.chain_frames if self.cfg.loss.flow_chain else 0)
        if self.device.type == "cuda":  # the frames and priors live on the GPU: no host copy a step
            self.data.to(self.device)
        self.held_out = self.data.hold_out(self.cfg.train.holdout_every, self.cfg.train.holdout_min_frames)
        if not resume:
            self.cfg = resolve_schedule(self.cfg, self.data.n_frames)
        if ckpt is None:  # seed before building the model: a run's initial weights depend only on its config
            torch.manual_seed(self.cfg.train.seed)
            np.random.seed(self.cfg.train.seed)
            random.seed(self.cfg.train.seed)
        self.model = NSFFModel(self.cfg.model, self.data.meta).to(self.device)
        self.model.amp = use_bf16(self.cfg.train.amp, self.device)
        if self.cfg.train.compile:
            self.model.compile_fields()
        # fused: one kernel for all parameters; the default per-tensor loop took 174 ms a step for the 18.6 M
        # parameters of per-frame planes against 28 ms on this CPU (and is the larger share of a small step)
        self.optimizer = torch.optim.Adam(parameter_groups(self.model, self.cfg.train.lr), lr=self.cfg.train.lr,
                                          fused=True)
        self.generator = torch.Generator().manual_seed(self.cfg.train.seed)
        self.step = 0
        if ckpt is not None:
            self._restore(load_checkpoint(ckpt))  # on the CPU: RNG states must stay CPU tensors
        if not resume:
            self._start_new()
        self._trim_log()
        self._stop_signal: str | None = None

    # -- run folder ----------------------------------------------------------------------------------------

    def _start_new(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.cfg.save(self.run_dir / "config.json")
        write_json(self.run_dir / "run.json", {"scene": str(self.scene_dir.resolve()),
                                               "scene_sha256": scene_fingerprint(self.scene_dir),
                                               "preset": self.cfg.preset, "device": str(self.device),
                                               "started": time.time(),
                                               "held_out_frames": [self.data.meta.names[k] for k in self.held_out]})

    def _restore(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        _set_rng_state(state["rng"], self.generator)

    def state(self) -> dict:
        return {"step": self.step, "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "rng": _rng_state(self.generator), "config": self.cfg.to_json(),
                "scene_meta": self.data.meta.to_json()}

    def checkpoint(self) -> Path:
        return save_checkpoint(self.run_dir, self.step, self.state(), self.cfg.train.keep_checkpoints)

    @property
    def log_path(self) -> Path:
        return self.run_dir / "log.jsonl"

    def _trim_log(self) -> None:
        """Drop log lines past the restored step: they are recomputed identically after a resume."""
        if not self.log_path.exists():
            return
        lines = [ln for ln in self.log_path.read_text().splitlines() if ln.strip()]
        kept = [ln for ln in lines if json.loads(ln)["step"] <= self.step]
        if len(kept) != len(lines):
            tmp = self.log_path.with_suffix(".tmp")
            tmp.write_text("".join(ln + "\n" for ln in kept))
            tmp.replace(self.log_path)

    # -- loop ----------------------------------------------------------------------------------------------

    def train_step(self) -> dict:
        """One optimisation step. Its figures come back as 0-d tensors on the training device: reading one waits
        for the device, so the loop reads them (`log_row`) only on the steps it logs."""
        tc = self.cfg.train
        lr = learning_rate(self.step, self.cfg)
        for g in self.optimizer.param_groups:
            g["lr"] = lr * g.get("lr_scale", 1.0)
        mining = tc.mining_fraction if self.step < tc.mining_steps else 0.0
        batch = self.data.sample(self.generator, tc.rays, mining)
        out = self.model.training_pass(batch, self.step)
        loss, terms = total_loss(out, batch, self.cfg.loss, self.step)
        self.optimizer.zero_grad(set_to_none=True)
        finite = bool(torch.isfinite(loss))  # the step's one wait: a non-finite batch must not reach the weights
        if finite:
            loss.backward()
            self.optimizer.step()
        self.step += 1
        row = {"step": self.step, "loss": loss.detach(), **terms,
               "mse": ((out["rgb"].detach() - batch.rgb.to(self.device)) ** 2).mean(), "lr": lr}
        if not finite:
            row["skipped"] = True
        return row

    @staticmethod
    def log_row(row: dict) -> dict:
        """A `train_step` row as the log holds it: floats, and the batch's PSNR in place of its MSE."""
        r = {k: float(v) if isinstance(v, torch.Tensor) else v for k, v in row.items()}
        mse = r.pop("mse")
        r["psnr"] = -10 * math.log10(max(mse, 1e-10)) if math.isfinite(mse) else float("nan")
        return r

    def train(self, steps: int | None = None, minutes: float | None = None, finish: bool = True) -> TrainResult:
        """Train up to `steps` total steps (default: the config's) or for `minutes` of wall time. `finish`: then
        write the last preview, the textured renders' sources and the held-out scores (a benchmark that scores
        the run's checkpoints itself leaves them out: the sources are a full render of every frame)."""
        tc = self.cfg.train
        if steps is not None and steps != tc.steps:
            tc.steps = steps  # a run may be given a longer (or shorter) budget, also on resume
            self.cfg.save(self.run_dir / "config.json")
        t0 = time.perf_counter()
        deadline = t0 + minutes * 60 if minutes else None
        start_step = self.step
        fitted = (start_step, t0)  # the step and time the next schedule fit measures the step rate from
        shown = 0.0  # the fraction last reported: it never goes back
        handlers = self._install_signals()
        stopped = "done"
        try:
            with open(self.log_path, "a") as log:
                while self.step < tc.steps:
                    row = self.train_step()
                    elapsed = time.perf_counter() - t0
                    since_fit = t0 + elapsed - fitted[1]
                    if deadline and (self.step - start_step == 10 or since_fit >= 0.05 * (deadline - t0)):
                        fitted = self._fit_schedule_to_deadline(fitted, deadline)
                    if self.step % tc.log_every == 0 or self.step == tc.steps:
                        row = self.log_row(row)
                        row["time_s"] = round(elapsed, 3)
                        log.write(json.dumps(row) + "\n")
                        log.flush()
                        if deadline:  # the step total is refitted as the rate settles; the time share holds
                            shown = max(shown, 1.0 if self.step >= tc.steps else min(elapsed / (deadline - t0), 1.0))
                            what = f"step {self.step}"
                        else:
                            shown, what = self.step / tc.steps, f"step {self.step} of {tc.steps}"
                        self.progress("train", shown, f"{what}, training-batch PSNR {row['psnr']:.1f} dB")
                    if self.step % tc.checkpoint_every == 0:
                        self.checkpoint()
                    if self.step % tc.preview_every == 0:
                        self.preview()
                    if self._stop_signal:
                        stopped = "signal" if self._stop_signal.startswith("SIG") else "stopped"
                        break
                    if deadline and time.perf_counter() >= deadline:
                        stopped = "time"
                        break
        finally:
            self._restore_signals(handlers)
        path = self.checkpoint()
        quality, rate = None, None
        self.model.step = self.step  # the step the weights are at, as `load_trained_model` sets it
        if finish and stopped != "signal":  # a signalled process should exit promptly
            self.preview()
            self.write_sources()
            quality, rate = self.score()
        return TrainResult(self.run_dir, self.step, stopped, path, quality, rate)

    def write_sources(self) -> Path:
        """The run's source frames at the current step (`sources.write_sources`): what its textured renders read."""
        from nsff_core.sources import write_sources

        self.model.eval()
        try:
            return write_sources(self.model, self.scene_dir, self.run_dir, self.cfg.texture, self.held_out,
                                 self.progress, self.cfg.subject)
        finally:
            self.model.train()

    def score(self) -> tuple[dict | None, float | None]:
        """Score the held-out frames at the current step into run.json ("quality"): the textured render, and the
        fields' own under "field_only" (`evaluation.score_held_out`), None when none are held out; and time a
        textured frame ("render_s_per_megapixel", `evaluation.render_rate`), None without source frames."""
        from nsff_core.evaluation import render_rate, score_held_out, subject_sweep
        from nsff_core.sources import SourceFrames, sources_state

        self.model.eval()
        sources = (SourceFrames(self.run_dir, self.model, self.cfg.texture, exclude=self.held_out,
                                subject=self.cfg.subject)
                   if sources_state(self.run_dir, self.model) == "ready" else None)
        quality, rate = None, None
        with torch.no_grad():
            if self.held_out:
                quality = {"step": self.step, **score_held_out(self.model, self.data, self.held_out, self.progress,
                                                               sources)}
                if sources is not None:  # the held-out frames score captured views; a shot sweeps between them
                    quality["subject_sweep"] = subject_sweep(self.model, sources)
            if sources is not None and sources.usable:
                rate = render_rate(self.model, sources, sources.usable[0])
        self.model.train()
        write_json(self.run_dir / "run.json", {**read_json(self.run_dir / "run.json"), "quality": quality,
                                               "render_s_per_megapixel": rate})
        return quality, rate

    def _fit_schedule_to_deadline(self, since: tuple[int, float], deadline: float) -> tuple[int, float]:
        """With a time budget, set the run's length (and so its lr schedule) from the step rate measured since
        `since` (step, perf_counter time); returns (step, time) of this fit. The loop refits every 5% of the
        budget: the rate changes within a run (rfct-cpu's steps slow down 2x when the blur kernel switches
        on), and a fit from the first steps alone left the lr far above its final value at the deadline."""
        now = time.perf_counter()
        rate = (self.step - since[0]) / max(now - since[1], 1e-9)
        self.cfg.train.steps = self.step + max(int(rate * (deadline - now)), 1)
        self.cfg.save(self.run_dir / "config.json")
        return self.step, now

    def request_stop(self, reason: str = "request") -> None:
        """Stop after the current step with a checkpoint (signals, a cancelled job, a test)."""
        self._stop_signal = reason

    def _install_signals(self):
        def stop(signum, frame):
            self.request_stop(signal.Signals(signum).name)
        try:
            return {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
        except ValueError:  # not the main thread: the caller handles stopping
            return {}

    @staticmethod
    def _restore_signals(handlers) -> None:
        for s, h in handlers.items():
            signal.signal(s, h)

    def preview(self) -> Path:
        """A small render of the middle training view at its own time."""
        meta: SceneMeta = self.data.meta
        k = len(meta.names) // 2
        cam = meta.frame_intrinsics[k]
        # the shorter side at preview_height: a portrait clip's preview as sharp as a landscape one's
        scale = min(self.cfg.train.preview_height, cam.width, cam.height) / min(cam.width, cam.height)
        intr = cam.scaled(max(1, round(cam.width * scale)), max(1, round(cam.height * scale)))
        self.model.eval()
        with torch.no_grad():
            img = render_image(self.model, self.model.c2w[k], intr, SceneMeta.field_time(meta.times[k]),
                               self.cfg.train.chunk)["rgb"]
        self.model.train()
        path = self.run_dir / "previews" / f"step_{self.step:07d}.png"
        write_rgb(path, img.cpu().numpy())
        write_rgb(self.run_dir / PREVIEW_LATEST, img.cpu().numpy())
        return path


def read_log(run_dir: str | Path) -> list[dict]:
    p = Path(run_dir) / "log.jsonl"
    return [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()] if p.exists() else []
