"""The RQ jobs: prepare, train and render one scene or render, writing progress into the records.

Each job re-reads its record and stops quietly when the resource was canceled or deleted meanwhile. Errors a
user can act on (a bad clip, too little camera motion, a bad path) fail the resource with a code and message
at once; anything else raises, and RQ retries the stage (training resumes from its newest checkpoint). The
last failed attempt, or a job whose worker died, reaches `on_stage_failure`. nsff_core (torch) is imported
inside the jobs only, in the work horse, never in the worker's parent process.
"""
from __future__ import annotations

import ctypes
import dataclasses
import logging
import os
import shutil
import signal
import sys
import time
import zipfile
from pathlib import Path

from rq import get_current_job

from worker import archives, queue
from worker.failures import internal, without_paths
from worker.records import ACTIVE, Records
from worker.settings import Settings
from worker.specs import RenderSpec, SceneSpec
from worker.storage import prepared_key, record_key, render_key, run_key, scene_key, upload_key

log = logging.getLogger("bullettime.jobs")
# with a bucket as the storage, a new checkpoint is pushed at the next progress report (within a second), so a
# worker host lost mid-train costs at most a checkpoint interval and that second; the log and the preview follow
# at least this often
SYNC_INTERVAL_S = 10.0


class Canceled(Exception):
    """The resource left the state this job serves (canceled or deleted): stop without touching it."""


class Interrupted(Exception):
    """The worker is shutting down (SIGTERM): training checkpointed; the stage goes back on the queue
    without spending one of its retries."""


def die_with_worker() -> None:
    """A work horse must not outlive its worker: the job of a SIGKILLed worker is re-queued, and an orphaned
    horse would go on writing beside the retry. Linux delivers SIGKILL to us when the worker dies."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG


class _Context:
    def __init__(self):
        die_with_worker()
        job = get_current_job()
        self.job = job
        self.conn = job.connection
        self.settings = Settings.from_env()
        self.records = Records(self.conn)
        self.storage = self.settings.open_storage()


def progress_info(fraction: float, message: str, eta_s: float | None = None, step: str | None = None) -> dict:
    """A record's `progress`: fraction in [0, 1] (a scene's over all its stages, `SCENE_BANDS`), what is
    happening, the step running in a studio's words, seconds left in it (None: unknown), when."""
    return {"fraction": round(min(max(fraction, 0.0), 1.0), 4), "message": message, "eta_s": eta_s,
            "step": step, "updated_at": round(time.time(), 3)}


# nsff_core's stage names in a studio's words, for the progress line
STAGE_WORDS = {"frames": "reading the frames", "initial_masks": "first motion masks", "poses": "camera poses",
               "undistort": "undistorting the frames", "triangulate": "placing the scene's points",
               "flow": "optical flow", "depth": "depth prior", "motion_masks": "motion masks", "sources": "textures",
               "bounds": "scene bounds", "write": "writing the scene", "train": "training", "eval": "scoring",
               "render": "rendering", "moment": "frozen moments", "subject": "the subject", "done": "done"}


# a stage's nsff_core steps each count 0..1 on their own: their share of the stage's one bar (about their share of
# its time on a 4-minute run), so the bar never jumps back when training hands over to the textures and scores
# a scene's one progress bar from upload to ready: each stage's fraction in its share of the whole (so it never
# drops when training starts); the shares are about the stages' times on a CPU worker
SCENE_BANDS = {"prepare": (0.0, 0.1), "train": (0.1, 1.0)}


class Reporter:
    """The progress callback handed to nsff_core: writes {fraction, message, eta_s} into the record and the
    job's meta at most once a second, and raises Canceled once the record is no longer in `state`; the fraction
    shown never goes down within an attempt (a job of several steps hands it `progress.phased` fractions)."""

    def __init__(self, ctx: _Context, kind: str, rid: str, state: str, stage: str, interval_s: float = 1.0):
        self.ctx, self.kind, self.rid, self.state, self.stage = ctx, kind, rid, state, stage
        self.interval_s = interval_s
        self.shown = 0.0
        self.t0 = time.monotonic()
        self.f0: float | None = None
        self.last = 0.0
        self.sync_folder: Path | None = None  # a workdir whose new files go to the store as the stage runs
        self.last_sync = time.monotonic()
        self.synced: list = []  # the checkpoints as last pushed
        # (local file, its key): once the file exists (and is in the store) the record says so, under `preview`
        self.announce: tuple[Path, str] | None = None

    def __call__(self, step: str, fraction: float, message: str) -> None:
        from nsff_core.checkpoints import checkpoints

        t = time.monotonic()
        fraction = self.shown = max(self.shown, fraction)
        if self.f0 is None:
            self.f0, self.t0 = fraction, t
        # a new checkpoint goes to the store at once, not at the next throttled report: a fast run writes
        # several a second, and a host lost before they are pushed would lose them all
        found = checkpoints(self.sync_folder) if self.sync_folder is not None else []
        if t - self.last < self.interval_s and fraction < 1.0 and found == self.synced:
            return
        self.last = t
        rate = (fraction - self.f0) / max(t - self.t0, 1e-6)
        eta = round((1.0 - fraction) / rate, 1) if rate > 0 else None
        words = STAGE_WORDS.get(step, step.replace("_", " "))
        lo, hi = SCENE_BANDS.get(self.stage, (0.0, 1.0)) if self.kind == "scene" else (0.0, 1.0)
        progress = progress_info(lo + (hi - lo) * fraction, f"{words.capitalize()}: {message}", eta, words)
        announcing = self.announce is not None and self.announce[0].exists()
        if self.sync_folder is not None:
            self._sync(t, found, now=announcing)  # the preview in the store before the record points at it
        extra = {}
        if announcing:
            extra["preview"], self.announce = self.announce[1], None
        rec = self.ctx.records.transition(self.kind, self.rid, only_from={self.state}, stage=self.stage,
                                          progress=progress, **extra)
        if rec is None:
            raise Canceled(self.rid)
        self.ctx.job.meta["progress"] = progress
        self.ctx.job.save_meta()

    def _sync(self, t: float, found: list, now: bool = False) -> None:
        """Push the workdir when a checkpoint came or went (`found`: the checkpoints there now), every
        SYNC_INTERVAL_S, or `now`."""
        from nsff_core.checkpoints import checkpoint_dir

        if now or found != self.synced or t - self.last_sync >= SYNC_INTERVAL_S:
            last = checkpoint_dir(self.sync_folder).relative_to(self.sync_folder).as_posix() + "/"
            self.ctx.storage.sync(self.sync_folder, last=(last,))
            self.synced, self.last_sync = found, time.monotonic()


def _measure(ctx: _Context, rec: dict | None) -> None:
    """Count what the record's stages have stored so far against its tenant's quota."""
    if rec is not None:
        ctx.records.measured(rec["kind"], rec["id"], rec["tenant"],
                             ctx.storage.bytes_under(record_key(rec["kind"], rec["id"])))


def _fail(ctx: _Context, kind: str, rid: str, code: str, message: str) -> None:
    """Fail the resource with an error the user can act on (its message without the server's paths)."""
    log.warning("%s %s failed: %s: %s", kind, rid, code, message)
    message = without_paths(message)
    rec = ctx.records.transition(kind, rid, "failed", only_from=ACTIVE[kind], error={"code": code, "message": message})
    _measure(ctx, rec)
    if rec is not None and kind == "scene":
        fail_waiting_renders(ctx.records, rid, message)


def fail_waiting_renders(records: Records, scene_id: str, why: str) -> None:
    """A failed scene fails the renders queued behind it, saying why."""
    for render_id in records.waiting(scene_id):
        if records.claim_waiting(scene_id, render_id):
            records.transition("render", render_id, "failed", only_from=ACTIVE["render"], error={
                "code": "scene_failed", "message": f"its scene {scene_id} failed: {why}"})


# -- prepare --------------------------------------------------------------------------------------------------

def _extract_capture(archive: Path, dest: Path) -> Path:
    """Unpack a frames-plus-poses zip (refusing paths that leave `dest`); returns the folder holding
    transforms.json or poses_bounds.npy (the archive's top level or its single top folder)."""
    from nsff_core.prepare.errors import PrepareError
    from nsff_core.prepare.options import FRAMES_STAGE

    if not dest.exists() or not any(dest.iterdir()):
        tmp = dest.with_name(dest.name + ".partial")
        shutil.rmtree(tmp, ignore_errors=True)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            archives.check(archive, unpack_to=dest.parent)
            with zipfile.ZipFile(archive) as z:
                z.extractall(tmp)
        except archives.ArchiveProblem as e:
            raise PrepareError(FRAMES_STAGE, e.code, e.message, e.hint) from None
        except zipfile.BadZipFile as e:  # a sound directory over damaged data (a CRC error)
            raise PrepareError(FRAMES_STAGE, "invalid_archive", f"the zip's contents are damaged ({e})",
                               "zip the frames again and upload the new archive") from None
        os.replace(tmp, dest)  # over an empty folder too
    for d in [dest, *sorted(p for p in dest.iterdir() if p.is_dir())]:
        if (d / "transforms.json").is_file() or (d / "poses_bounds.npy").is_file():
            return d
    raise PrepareError(FRAMES_STAGE, "no_poses", "the archive holds no transforms.json or poses_bounds.npy",
                       "put the frames and transforms.json (or poses_bounds.npy) at the top of the zip")


def prepare_job(scene_id: str) -> str:
    ctx = _Context()
    scene = ctx.records.transition("scene", scene_id, "preparing", only_from={"queued", "preparing"},
                                   stage="prepare", error=None, progress=progress_info(0.0, "starting to prepare"))
    if scene is None:
        done = ctx.records.get("scene", scene_id)
        if done and done["state"] == "training" and not queue.is_pending(ctx.conn, "train", scene_id):
            # an earlier attempt prepared the scene but died before queuing its training
            queue.enqueue_train(ctx.conn, ctx.settings, scene_id, _train_budget_s(ctx.settings, done))
            return "prepared earlier; training queued"
        return "skipped: not queued"
    from nsff_core.prepare.errors import PrepareError
    from nsff_core.prepare.pipeline import prepare
    from nsff_core.shots import OUTPUT_SIZES, output_size

    st = ctx.storage
    report = Reporter(ctx, "scene", scene_id, "preparing", "prepare")
    options = SceneSpec.model_validate(scene["options"]).prepare_options()
    try:  # the prepared scene is pushed when the stage ends, failed or not (its report.json says why)
        with st.workdir(upload_key(scene_id), pull=True, push=False) as up, \
                st.workdir(f"{scene_key(scene_id)}/capture", pull=False, push=False) as capture, \
                st.workdir(prepared_key(scene_id), pull=False, push=True) as out:
            upload = up / scene["input"]["file"]
            try:
                inp = upload if scene["input"]["kind"] == "video" else _extract_capture(upload, capture)
                result = prepare(inp, out, options, report)
            except PrepareError as e:
                _fail(ctx, "scene", scene_id, e.code, str(e))
                return f"failed: {e.code}"
    except Canceled:  # nothing pushed: the scene may be gone
        return "canceled"
    p, working = result["poses"], tuple(result["source"]["working_size"])
    summary = {"frames": p["total"], "registered": p["registered"], "pose_source": p["source"],
               "clip_frames": result["frames"]["in_range"], "stride": result["frames"]["stride"],
               "points": p.get("points", p.get("triangulated_points")),  # COLMAP's, or from known poses
               "flow": result["flow"]["method"], "depth_prior": result["depth_prior"]["source"],
               "depth_prior_s": result["depth_prior"]["seconds"],
               "masked_fraction": result["motion_masks"]["masked_fraction"], "warnings": result["warnings"],
               "working_size": result["source"]["working_size"], "source_size": result["source"]["source_size"],
               "subject": {k: result["subject"][k] for k in ("seed", "seed_frame", "subject_fraction", "why_none")
                           if k in result["subject"]},
               "render_sizes": {name: output_size(name, working, working, result["source"]["source_size"]
                                                  if result["source"].get("full_size_kept") else None)
                                for name in OUTPUT_SIZES}}
    budget = _train_budget_s(ctx.settings, scene)
    rec = ctx.records.transition("scene", scene_id, "training", only_from={"preparing"}, stage="train",
                                 prepare=summary,
                                 progress=progress_info(SCENE_BANDS["train"][0],
                                                        "queued: waiting for a free training worker"))
    _measure(ctx, rec)
    if rec:
        queue.enqueue_train(ctx.conn, ctx.settings, scene_id, budget)
    return "prepared"


# -- train ----------------------------------------------------------------------------------------------------

def _train_budget_s(settings: Settings, scene: dict) -> float:
    return SceneSpec.model_validate(scene["options"]).train_budget_s(settings.train_minutes)


def train_job(scene_id: str) -> str:
    ctx = _Context()
    scene = ctx.records.get("scene", scene_id)
    if scene is not None and scene["state"] == "ready":  # an earlier attempt finished; release its renders
        release_waiting_renders(ctx.records, ctx.conn, ctx.settings, scene_id)
    if scene is None or scene["state"] != "training":
        return "skipped: not training"
    # no longer "queued": a worker has it (the fraction a resumed attempt had is kept)
    ctx.records.transition("scene", scene_id, only_from={"training"}, progress=progress_info(
        (scene.get("progress") or {}).get("fraction", 0.0), "starting training"))
    from nsff_core.checkpoints import is_checkpoint, latest_checkpoint
    from nsff_core.config import Config
    from nsff_core.progress import TRAIN_PHASES, phased
    from nsff_core.scene_data import SceneError
    from nsff_core.trainer import PREVIEW_LATEST, RunError, Trainer

    spec, s, st = SceneSpec.model_validate(scene["options"]), ctx.settings, ctx.storage
    run_prefix = run_key(scene_id)
    stored = st.keys(run_prefix)
    if stored and not any(is_checkpoint(k) for k in stored):
        # an attempt that died before its first checkpoint: keep it aside, start afresh
        st.move_prefix(run_prefix, f"{scene_key(scene_id)}/run.incomplete-{int(time.time())}")
    report = Reporter(ctx, "scene", scene_id, "training", "train")
    progress = phased(report, TRAIN_PHASES)
    try:
        with st.workdir(prepared_key(scene_id), pull=True, push=False) as prepared, \
                st.workdir(run_prefix, pull=True, push=True) as run:
            report.sync_folder = run  # checkpoints reach the store while training runs
            report.announce = (run / PREVIEW_LATEST, f"{run_prefix}/{PREVIEW_LATEST}")
            try:
                if latest_checkpoint(run) is not None:  # a retry, or a job whose worker died: go on from there
                    trainer = Trainer(prepared, run, resume=True, device=s.device, progress=progress)
                    result = trainer.train()
                else:
                    cfg = Config.from_json(scene["train_config"])
                    trainer = Trainer(prepared, run, cfg, device=s.device, progress=progress)
                    steps, minutes = spec.training_length(s.train_minutes)
                    result = trainer.train(steps=steps, minutes=minutes)
            except (SceneError, RunError, ValueError) as e:
                _fail(ctx, "scene", scene_id, "train_failed", str(e))
                return "failed: train_failed"
            # the last preview may come after the last progress report: the ready record names it (once pushed)
            preview = {"preview": report.announce[1]} if report.announce and report.announce[0].exists() else {}
            if result.stopped == "signal":  # SIGTERM from a worker shutting down: back on the queue, resumes there
                st.sync(run)  # the checkpoint it just wrote
                raise Interrupted(f"training stopped by a signal at step {result.step}; it resumes from the "
                                  "checkpoint")
    except Canceled:
        return "canceled"
    rec = ctx.records.transition("scene", scene_id, "ready", only_from={"training"}, stage="done",
                                 train={"steps": result.step, "checkpoint": result.checkpoint.name,
                                        "preset": scene["train_config"]["preset"],
                                        "render_s_per_megapixel": result.render_s_per_megapixel},
                                 quality=result.quality, **preview,
                                 progress=progress_info(1.0, f"trained {result.step} steps", 0.0))
    _measure(ctx, rec)
    if rec:
        release_waiting_renders(ctx.records, ctx.conn, s, scene_id)
    return f"trained {result.step} steps"


def release_waiting_renders(records: Records, conn, settings: Settings, scene_id: str) -> None:
    for render_id in records.waiting(scene_id):
        if records.claim_waiting(scene_id, render_id):
            try:
                queue.enqueue_render(conn, settings, render_id)
            except BaseException:
                records.add_waiting(scene_id, render_id)  # still owed a render: the next release enqueues it
                raise


# -- render ---------------------------------------------------------------------------------------------------

def render_job(render_id: str) -> str:
    ctx = _Context()
    r = ctx.records.transition("render", render_id, "rendering", only_from={"queued", "rendering"}, stage="render",
                               error=None, progress=progress_info(0.0, "starting to render"))
    if r is None:
        return "skipped: not queued"
    began = time.monotonic()  # the job's own seconds: start-up (torch imported in this horse) to stored result
    from nsff_core.camera_paths import CameraPathError, read_camera_path, write_camera_path
    from nsff_core.novel_views import load_trained_model, render_path, shot_renderer
    from nsff_core.shots import output_size, shot_path, size_asked
    from nsff_core.sources import SourceFrames, sources_state

    spec, st = RenderSpec.model_validate(r), ctx.storage
    report = Reporter(ctx, "render", render_id, "rendering", "render")
    try:  # the result is pushed once it is whole; the render is ready only after that
        with st.workdir(run_key(r["scene_id"]), pull=True, push=False) as run, \
                st.workdir(render_key(render_id), pull=True, push=True) as out:
            for old in out.glob("work-*"):  # what a killed earlier attempt left half-done
                shutil.rmtree(old, ignore_errors=True)
            work = out / f"work-{int(time.time() * 1000)}"
            try:
                model = load_trained_model(run, ctx.settings.device, render_samples=spec.samples or 0)
                # a run trained before textured renders has no source frames: it renders with the fields' colours
                sources = (SourceFrames(run, model) if spec.textured and sources_state(run, model) == "ready"
                           else None)
                meta = model.meta
                path_file = out / "camera_path.json"
                posted = path_file.exists()  # a studio's own path, kept as it was sent
                cp = read_camera_path(path_file) if posted else \
                    shot_path(spec.preset.shot(), meta.world_cameras(), meta.times, meta.intrinsics)
                asked = size_asked(spec.size, posted, bool(spec.preset and (spec.preset.width or spec.preset.height)))
                w, h = output_size(asked, (cp.width, cp.height), (meta.intrinsics.width, meta.intrinsics.height),
                                   sources.full_size if sources else None)
                cp = dataclasses.replace(cp, width=w, height=h)
                if not posted:
                    write_camera_path(path_file, cp)
                frames_began = time.monotonic()
                result = render_path(model, cp, work, spec.mode, progress=report, sources=sources,
                                     renderer=spec.renderer)
                frames_s = time.monotonic() - frames_began
                tmp_zip = work / "frames.zip.tmp"
                with zipfile.ZipFile(tmp_zip, "w", zipfile.ZIP_STORED) as z:  # PNGs are compressed already
                    for f in result.frames:
                        z.write(f, f"frames/{f.name}")
                os.replace(tmp_zip, work / "frames.zip")
            except (CameraPathError, ValueError) as e:
                shutil.rmtree(work, ignore_errors=True)
                _fail(ctx, "render", render_id, "render_failed", str(e))
                return "failed: render_failed"
            except Canceled:
                shutil.rmtree(work, ignore_errors=True)
                raise
            final = out / "result"
            if final.exists():  # an earlier attempt finished but its record was not updated: keep the first
                shutil.rmtree(work)
            else:
                os.replace(work, final)
            video_bytes = (final / "video.mp4").stat().st_size
    except Canceled:
        return "canceled"
    took = time.monotonic() - began
    _measure(ctx, ctx.records.transition("render", render_id, "ready", only_from={"rendering"}, stage="done", result={
        "frames": len(result.frames), "width": cp.width, "height": cp.height, "fps": cp.fps,
        "video_bytes": video_bytes, "textured": sources is not None,
        "renderer": shot_renderer(spec.renderer, spec.mode, sources),
        "seconds": {"frames": round(frames_s, 3), "total": round(took, 3)}},
        progress=progress_info(1.0, f"rendered {len(result.frames)} frames", 0.0)))
    # what a render of this scene costs besides its frames, for the page's next estimate (`render_overhead_s`)
    ctx.records.transition("scene", r["scene_id"], None, render_overhead_s=round(took - frames_s, 3))
    return f"rendered {len(result.frames)} frames"


# -- failures RQ reports --------------------------------------------------------------------------------------

def on_stage_failure(job, connection, exc_type, exc_value, tb) -> None:
    """RQ's failure callback (also for a job whose worker died). Marks the resource failed once no retry is
    left; before that it records the failed attempt, and RQ re-queues the job."""
    stage, rid = job.id.split("-", 1)
    kind = "render" if stage == "render" else "scene"
    records = Records(connection)
    active = ACTIVE[kind]
    name = exc_type.__name__ if exc_type else "AbandonedJobError"
    if name == "Interrupted" and job.retries_left is not None:
        job.retries_left += 1  # RQ takes one off as it re-queues: a shutdown is not a failed attempt
        records.transition(kind, rid, only_from=active, last_attempt_error=f"{stage} interrupted by a worker "
                           "shutdown; it starts again (training from its checkpoint) on the next worker")
        return
    why = {"AbandonedJobError": "its worker stopped responding (killed or lost)",
           "JobTimeoutException": "it ran past its stage time limit",
           "WorkHorseKilled": f"its process was killed ({exc_value}; out of memory?)"}.get(name, "an internal error")
    log.warning("%s %s failed: %s attempt: %s: %s", kind, rid, stage, name, exc_value)
    if job.retries_left:
        records.transition(kind, rid, only_from=active, last_attempt_error=f"{stage} attempt failed: {why}; retrying")
        return
    code = {"AbandonedJobError": "worker_lost", "JobTimeoutException": "timeout",
            "WorkHorseKilled": "worker_lost"}.get(name, "internal_error")
    message = f"{internal(stage)}; no retry is left" if code == "internal_error" else \
        f"{stage} failed and no retry is left: {why}"
    rec = records.transition(kind, rid, "failed", only_from=active, error={"code": code, "message": message})
    if rec is not None and kind == "scene":
        fail_waiting_renders(records, rid, why)


class WorkHorseKilled(Exception):
    pass


def on_horse_killed(job, retpid: int, ret_val: int, rusage) -> None:
    """RQ's hook for a work horse that died without raising (SIGKILL, OOM, segfault, RQ's hard time limit):
    RQ skips the failure callback then, so call it here (before RQ re-queues or fails the job)."""
    sig = os.WTERMSIG(ret_val) if os.WIFSIGNALED(ret_val) else None
    if sig == signal.SIGTERM:  # passed on by a worker shutting down (runner.BulletTimeWorker)
        on_stage_failure(job, job.connection, Interrupted, Interrupted("worker shutdown"), None)
        return
    what = f"signal {sig}" if sig else f"exit status {os.WEXITSTATUS(ret_val)}"
    on_stage_failure(job, job.connection, WorkHorseKilled, WorkHorseKilled(what), None)
