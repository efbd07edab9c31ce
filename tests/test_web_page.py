"""The studio web page in a real browser: Playwright drives Debian's headless Chromium against a real stack
(redis-server, `bullettime serve`, a worker): sign in, upload the sample clip, watch it prepare and train,
design a bullet shot, render it and see the video play; and the messages for a bad key, a rejected upload and
a failed job. Each step's screenshot is written under $BULLETTIME_SCREENSHOTS (default: the test's tmp dir)."""
from __future__ import annotations

import json
import math
import os
import re
import shutil
from pathlib import Path

import pytest

from nsff_core.config import TRAINING_PRESETS, TrainConfig
from nsff_core.prepare.options import FrameSelection
from service.schemas import SceneOptions
from tests.stack import Stack, moment_times, write_static_clip

pytestmark = [pytest.mark.service, pytest.mark.browser]
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is a test dependency (./bootstrap.sh test)")
CHROMIUM = shutil.which("chromium")
if CHROMIUM is None:
    pytest.skip("Debian's chromium is not installed (./bootstrap.sh test installs it with apt-get when it runs as "
                "root)", allow_module_level=True)
expect = sync_api.expect
# As root, with no GPU and a closed network: no sandbox, software WebGL, no background calls home.
ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("web"), BULLETTIME_TRAIN_MINUTES="0.3")
    s.start_worker()
    yield s
    s.close()


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


class Shots:
    def __init__(self, folder: Path):
        self.folder, self.n = folder, 0
        folder.mkdir(parents=True, exist_ok=True)

    def __call__(self, page, name: str) -> Path:
        self.n += 1
        p = self.folder / f"{self.n:02d}-{name}.png"
        page.screenshot(path=str(p), full_page=True)
        return p


@pytest.fixture
def shots(request, tmp_path):
    root = Path(os.environ["BULLETTIME_SCREENSHOTS"]) if os.environ.get("BULLETTIME_SCREENSHOTS") else tmp_path
    s = Shots(root / request.node.name)
    yield s
    print(f"screenshots: {s.folder}")


@pytest.fixture
def page(browser, stack):
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(stack.url + "/")
    yield pg
    context.close()
    assert not errors, f"the page threw: {errors}"


def sign_in(page, key: str) -> None:
    page.get_by_label("API key").fill(key)
    page.keyboard.press("Enter")  # the form submits from the keyboard


def test_sign_in_upload_design_render_and_play(stack, page, small_clip, shots):
    key, _ = stack.create_key("web-studio")
    expect(page.get_by_role("heading", name="Sign in")).to_be_visible()
    shots(page, "sign-in")
    sign_in(page, key)
    expect(page.get_by_role("heading", name="Scenes", exact=True)).to_be_visible()
    expect(page.locator("#who")).to_have_text("web-studio")  # the key is named after its tenant: once
    presets = page.locator("select[name=preset] option")  # the API's own list, from its OpenAPI document
    expect(presets).to_have_count(len(TRAINING_PRESETS) + 1)
    assert presets.evaluate_all("els => els.map((e) => e.value)") == ["", *TRAINING_PRESETS]
    # the options' ranges and defaults are the API's too
    height = page.locator("input[name=height]")
    expect(height).to_have_attribute("placeholder", str(FrameSelection.height))
    h = SceneOptions.model_json_schema()["properties"]["height"]
    assert (height.get_attribute("min"), height.get_attribute("max")) == (str(h["minimum"]), str(h["maximum"]))
    m = SceneOptions.model_json_schema()["properties"]["max_frames"]["anyOf"][0]
    assert page.locator("input[name=max_frames]").get_attribute("min") == str(m["minimum"])

    page.locator("input[name=clip]").set_input_files(str(small_clip))
    # the subject boxed on a frame of the clip before it is uploaded: the page shows the clip from the disk
    picker = page.locator("#subject-picker")
    expect(picker).to_be_visible()
    expect(picker).to_have_attribute("data-duration", re.compile(r"\d"), timeout=10_000)
    page.locator("#subject-time").evaluate("el => { el.value = '0.5'; el.dispatchEvent(new Event('input', "
                                           "{bubbles: true})); }")
    expect(picker).to_have_attribute("data-shown", re.compile(r"^0\.5"), timeout=10_000)
    frame = page.locator("#subject-canvas").bounding_box()
    page.mouse.move(frame["x"] + 0.3 * frame["width"], frame["y"] + 0.2 * frame["height"])
    page.mouse.down()
    page.mouse.move(frame["x"] + 0.7 * frame["width"], frame["y"] + 0.9 * frame["height"], steps=5)
    page.mouse.up()
    drawn = picker.get_attribute("data-box")
    box = [float(v) for v in drawn.split(",")]
    assert box[0] == pytest.approx(0.5, abs=0.01) and box[1:] == pytest.approx([0.3, 0.2, 0.7, 0.9], abs=0.02), box
    expect(page.locator("#subject-readout")).to_contain_text("Box at 0.50 s")
    page.get_by_label("Name").fill("web take")
    shots(page, "upload-chosen")
    page.get_by_role("button", name="Upload").click()
    expect(page).to_have_url(re.compile(r"#/scenes/scn_"), timeout=30_000)
    expect(page.get_by_role("heading", name="web take")).to_be_visible()
    with stack.client(key) as c:  # the box drawn is the scene's subject_box
        assert c.get(f"/v1/scenes/{page.url.rsplit('/', 1)[-1]}").json()["options"]["subject_box"] == drawn
    # the status bar sampled every 100 ms over the whole job: within a stage it never goes backwards
    page.evaluate("""() => { window.seenProgress = []; setInterval(() => {
        const p = document.querySelector('#scene-status progress');
        const step = document.querySelector('#scene-step');
        if (p) window.seenProgress.push([p.getAttribute('aria-label'), p.value, step.textContent]); }, 100); }""")

    title = page.locator(".title-row .badge")
    expect(title).to_have_text("training", timeout=240_000)
    expect(page.get_by_role("progressbar", name="Scene progress")).to_be_visible()
    report = page.locator("#prepare-report")
    expect(report).to_contain_text("16 of 16")
    expect(report).to_contain_text("Depth prior")
    expect(report).to_contain_text("the scene's 3D points only")  # the tests' model store is empty
    expect(report).to_contain_text("The subject")  # what prepare took as it, and the frames showing it
    expect(report).to_contain_text("found from your box")
    if "The subjectnot found" in report.inner_text().replace("\n", ""):
        expect(page.locator("#subject-sheet")).to_have_count(0)
        expect(report).to_contain_text("subject_box=TIME,X0,Y0,X1,Y1")
    else:
        expect(page.locator("#subject-sheet")).to_be_visible()
        assert page.locator("#subject-sheet").evaluate("img => img.complete && img.naturalWidth") == 3 * 160
    shots(page, "training")
    expect(page.locator("#preview")).to_be_visible(timeout=60_000)  # the latest preview of the training
    expect(title).to_have_text("ready", timeout=240_000)
    # the sampler's next tick after the page showed ready (it samples every 100 ms: the last one may predate it)
    page.wait_for_function("() => window.seenProgress.length && window.seenProgress.at(-1)[1] === 100", timeout=5_000)
    seen = page.evaluate("window.seenProgress")
    # one bar from upload to ready that never goes backwards, each step named as it runs, in their order
    assert {label for label, _, _ in seen} == {"Scene progress"}, {label for label, _, _ in seen}
    values = [v for _, v, _ in seen]
    drops = [(a, b) for a, b in zip(values, values[1:]) if b < a]
    assert not drops and values[-1] == 100, drops[:5]
    steps = [t.split("Stage: ")[1].split(" · ")[0] for _, _, t in seen]
    named = list(dict.fromkeys(steps))  # in the order first shown
    order = ["optical flow", "training", "textures", "frozen moments", "scoring", "ready"]
    assert "training" in named and named[-1] == "ready", named
    shown = [s for s in named if s in order]
    assert shown == sorted(shown, key=order.index), named
    assert page.locator("#preview").evaluate("img => img.complete && img.naturalWidth > 0")
    # the missing depth model is told once, in the prepare report's warnings (whose sentence names the command
    # twice); the depth prior's row and the quality line told it again, the command with it
    text = page.locator("main").inner_text()
    assert text.count("no depth model was installed") == 1 and text.count("`bullettime models`") == 2, text
    # the preview large at the source (its short side the config's, at most the working frame's), shown as
    # rendered, not enlarged; its caption says its size
    natural = page.locator("#preview").evaluate("img => [img.naturalWidth, img.naturalHeight]")
    shown = page.locator("#preview").evaluate("img => img.clientWidth")  # inside its border
    with stack.client(key) as c:
        cams = c.get(f"/v1/scenes/{page.url.rsplit('/', 1)[-1]}/cameras").json()
    frame = cams.get("w") or cams["frames"][0]["w"], cams.get("h") or cams["frames"][0]["h"]
    assert min(natural) == min(TrainConfig.preview_height, *frame), (natural, frame)
    assert abs(shown - natural[0]) <= 1, (natural, shown)
    expect(page.locator(".preview figcaption")).to_contain_text(f"{natural[0]}×{natural[1]}")

    caption = page.locator("#designer-caption")
    expect(caption).to_have_attribute("data-cameras", "16", timeout=30_000)
    assert int(caption.get_attribute("data-points")) > 0
    assert page.locator("canvas.view3d").count() == 1  # WebGL came up (else a notice replaces the canvas)
    page.get_by_label("Preset", exact=True).select_option("bullet")
    page.get_by_label("Frames", exact=True).fill("8")
    # a shot is at the clip's own size unless asked otherwise, with what it will take to render said before
    size = page.locator("#render-size")
    expect(size).to_have_value("source")
    expect(size.locator("option[value=source]")).to_have_text("the clip's own size, 160×90")
    expect(page.locator("#render-estimate")).to_contain_text("The shot, 8 frames at 160×90: about")
    with stack.client(key) as c:
        rate = c.get(f"/v1/scenes/{page.url.rsplit('/', 1)[-1]}").json()["train"]["render_s_per_megapixel"]
    assert rate > 0 and float(page.locator("#render-estimate").get_attribute("data-seconds")) == pytest.approx(
        8 * 160 * 90 / 1e6 * rate)
    page.get_by_label("Width (px)").fill("96")
    page.get_by_label("Height (px)").fill("54")
    expect(caption).to_have_attribute("data-path-cameras", "8", timeout=10_000)
    expect(caption).to_contain_text("bullet path: 8 cameras, 96×54")
    expect(size).to_have_value("")  # the width and height typed are the size asked for
    expect(caption).to_contain_text("within the seen views")  # the sweep setting, said
    check_frozen_moment(stack, key, page, shots)

    # the path round-trips as nerfstudio JSON: download it, upload it back, the designer uses it
    with page.expect_download() as dl:
        page.get_by_role("button", name="Download path JSON").click()
    saved = Path(dl.value.path())
    path = json.loads(saved.read_text())
    assert len(path["camera_path"]) == 8 and path["render_width"] == 96
    page.locator("#path-upload").set_input_files(str(saved))
    expect(caption).to_contain_text("8 cameras")
    expect(page.get_by_role("button", name="Back to presets")).to_be_visible()
    broken = saved.with_name("broken.json")
    broken.write_text('{"camera_path": [')
    page.locator("#path-upload").set_input_files(str(broken))
    expect(page.locator("#designer-error")).to_contain_text("broken.json is not valid JSON")
    page.get_by_role("button", name="Back to presets").click()
    expect(caption).to_contain_text("bullet path: 8 cameras, 96×54")

    page.get_by_role("button", name="Quick preview (low resolution)").click()
    preview = page.locator("article.render").first
    expect(preview).to_contain_text("Quick preview")
    expect(preview).to_contain_text("4 samples a ray")  # a preview asks for fewer samples than the run's own
    expect(preview).to_have_attribute("data-state", "ready", timeout=240_000)
    assert preview.locator("video").evaluate("v => new Promise(r => v.readyState >= 1 ? r([v.videoWidth, "
                                             "v.videoHeight]) : v.onloadedmetadata = () => r([v.videoWidth, "
                                             "v.videoHeight]))") == [96, 54]  # at least 160 px, at most the shot
    assert preview.locator("video").evaluate("v => v.getBoundingClientRect().width") <= 4 * 96  # not stretched
    expect(preview).to_contain_text("a quick preview: smaller, fewer frames and samples")
    check_live_view(stack, key, page, shots, preview.get_attribute("data-render"))
    expect(preview).not_to_contain_text("the fields' colours only")  # textured from the clip's frames by default
    page.get_by_label(re.compile("Colours from your clip's frames")).uncheck()  # the full render with the fields'
    render = page.get_by_role("button", name="Render", exact=True)
    render.focus()
    page.keyboard.press("Enter")  # keyboard reachable
    card = page.locator("article.render").first
    expect(card.locator("h3")).to_have_text("Render")
    expect(card).to_contain_text("the fields' colours only")
    expect(card).to_have_attribute("data-state", "ready", timeout=240_000)
    video = card.locator("video")
    expect(video).to_be_visible()
    video.evaluate("v => v.play()")
    page.wait_for_function("v => v.currentTime > 0.1 && !v.paused", arg=video.element_handle(), timeout=20_000)
    assert video.evaluate("v => v.error") is None
    assert video.evaluate("v => [v.videoWidth, v.videoHeight]") == [96, 54]
    video.evaluate("v => { v.pause(); v.currentTime = 0.05; }")  # seeking: served by Range requests
    page.wait_for_function("v => !v.seeking && Math.abs(v.currentTime - 0.05) < 0.02", arg=video.element_handle())
    assert card.locator(".strip img").count() == 8
    assert card.get_by_role("link", name=re.compile("Download mp4")).get_attribute("href").endswith("/video.mp4")
    shots(page, "render-playing")
    assert video.get_attribute("poster").endswith("/frames/0.png")  # not black until played
    expect(card).to_contain_text("8 frames (0.27 s)")  # a short shot's length, which its player shows as 0:00
    check_players_fit(stack, key, page, shots)

    page.set_viewport_size({"width": 820, "height": 1180})  # a tablet held upright
    page.wait_for_timeout(300)
    if page.evaluate("document.documentElement.scrollWidth > window.innerWidth"):
        wide = page.evaluate("[...document.querySelectorAll('body *')].filter(e => e.getBoundingClientRect().right "
                             "> window.innerWidth + 1).map(e => e.tagName + '.' + e.className).slice(0, 8)")
        pytest.fail(f"the page scrolls sideways at tablet width; wider than the window: {wide}")
    shots(page, "tablet-width")

    page.get_by_role("link", name="← All scenes").click()
    row = page.locator("tr", has_text="web take")
    expect(row.locator(".badge")).to_have_text("ready")
    # what the tenant stores, as GET /v1/usage counts it (the upload, scene, run and the shots so far)
    with stack.client(key) as c:
        usage = c.get("/v1/usage").json()
    expect(page.locator("#usage")).to_contain_text(f"of {usage['max_active_jobs']} jobs queued or running")
    expect(page.locator("#usage")).to_contain_text("of 50.0 GiB stored")  # the README's unit for its 50 GiB quota
    stored = int(page.locator("#usage").get_attribute("data-stored"))
    assert stored > 0 and abs(stored - usage["stored_bytes"]) <= 0.05 * usage["stored_bytes"], (stored, usage)
    shots(page, "scene-list")


@pytest.mark.timed
def test_the_render_estimate_is_within_30_percent_of_the_render(stack, page, small_clip):
    """The estimate the designer shows before a textured render starts (its megapixels at the rate measured when
    the scene was scored, plus the start-up and storing the scene's quick preview took) within 30% of the time from
    the click to the render ready; then the scene flown through live (`check_live_flight`). Timed: the rate and
    the render must see the same idle machine, and so must the flight's frame rate."""
    key, _ = stack.create_key("web-estimate")
    sign_in(page, key)
    page.locator("input[name=clip]").set_input_files(str(small_clip))
    page.get_by_role("button", name="Upload").click()
    expect(page.locator(".title-row .badge")).to_have_text("ready", timeout=240_000)
    page.get_by_label("Frames", exact=True).fill("12")
    page.get_by_role("button", name="Quick preview (low resolution)").click()
    expect(page.locator("article.render").first).to_have_attribute("data-state", "ready", timeout=120_000)
    estimate = page.locator("#render-estimate")
    expect(estimate).to_contain_text("to start and store its last render", timeout=10_000)  # the preview's, measured
    expect(estimate).to_contain_text("The shot, 12 frames at 160×90")
    said = float(estimate.get_attribute("data-seconds"))
    page.get_by_role("button", name="Render", exact=True).click()
    expect(page.locator("article.render")).to_have_count(2)
    card = page.locator("article.render").first
    expect(card).to_have_attribute("data-state", "ready", timeout=120_000)
    with stack.client(key) as c:
        rec = c.get(f"/v1/renders/{card.get_attribute('data-render')}").json()
    real = rec["updated_at"] - rec["created_at"]
    print(f"estimate {said:.2f} s, render {real:.2f} s from the click to ready, the job's own {rec['result']['seconds']}")
    assert rec["result"]["textured"] and abs(said - real) <= 0.3 * real, (said, real, rec["result"]["seconds"])
    # the same idle machine plays the scene live: the bullet path of 8 cameras at 96x54, flown through
    page.get_by_label("Preset", exact=True).select_option("bullet")
    page.get_by_label("Frames", exact=True).fill("8")
    page.get_by_label("Width (px)").fill("96")
    page.get_by_label("Height (px)").fill("54")
    expect(page.locator("#designer-caption")).to_have_attribute("data-path-cameras", "8", timeout=10_000)
    check_live_flight(page)


def drawn_share(page, selector: str) -> float:
    """The share of a canvas's pixels that differ from its background (#10141b), from a screenshot of it."""
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(page.locator(selector).screenshot(), np.uint8), cv2.IMREAD_COLOR)
    return float((np.abs(img.astype(int) - [0x1b, 0x14, 0x10]).sum(-1) > 30).mean())


def check_frozen_moment(stack, key, page, shots) -> None:
    """The designer draws the scene frozen at the slider's moment (its points cover much of the view), reloads it
    when the slider moves, and flies the view through the path's cameras to the last one."""
    status = page.locator("#moment-status")
    expect(status).to_have_attribute("data-points", re.compile(r"\d{4,}"), timeout=30_000)
    sid = page.url.rsplit("/", 1)[-1]
    with stack.client(key) as c:
        cams = c.get(f"/v1/scenes/{sid}/cameras").json()
        path = c.get(f"/v1/scenes/{sid}/paths/bullet", params={"frames": 8, "width": 96, "height": 54}).json()
    times = moment_times([f["time"] for f in cams["frames"]])
    # the page says the capture's sweep (the widest angle between two cameras' optical axes), where it holds
    axes = [[f["transform_matrix"][r][2] for r in range(3)] for f in cams["frames"]]
    unit = [[a / math.sqrt(sum(x * x for x in ax)) for a in ax] for ax in axes]
    widest = max(math.degrees(math.acos(max(-1.0, min(1.0, sum(p * q for p, q in zip(a, b)))))) for a in unit
                 for b in unit)
    assert float(page.locator("#designer-span").get_attribute("data-degrees")) == pytest.approx(widest, abs=0.1)
    expect(page.locator("#designer-span")).to_contain_text(f"turn {int(widest + 0.5)}° around the scene")
    nearest = lambda t: min(times, key=lambda x: abs(x - t))  # noqa: E731
    assert abs(float(status.get_attribute("data-time")) - nearest(0.5)) < 1e-4
    shots(page, "designer-moment")
    assert drawn_share(page, "canvas.view3d") > 0.08  # the sparse points alone draw a few per cent
    page.locator("#path-time").evaluate("el => { el.value = '0.9'; el.dispatchEvent(new Event('input', {bubbles: true}));"
                                        " el.dispatchEvent(new Event('change', {bubbles: true})); }")
    page.wait_for_function("t => Math.abs(Number(document.querySelector('#moment-status').dataset.time) - t) < 1e-4"
                           " && !document.querySelector('#moment-status').hasAttribute('aria-busy')",
                           arg=nearest(0.9), timeout=20_000)
    assert int(status.get_attribute("data-ms")) < 10_000
    expect(page.locator("#designer-caption")).to_have_attribute("data-path-cameras", "8", timeout=10_000)
    canvas = page.locator("canvas.view3d")
    page.locator("#path-fly").click()
    expect(canvas).to_have_attribute("data-view-frame", "7", timeout=20_000)
    expect(canvas).to_have_attribute("data-flying", "false", timeout=20_000)
    last = json.loads(canvas.get_attribute("data-view-position"))
    centre = [path["camera_path"][-1]["camera_to_world"][k] for k in (3, 7, 11)]
    assert max(abs(a - b) for a, b in zip(last, centre)) < 1e-4 * (1 + max(map(abs, centre))), (last, centre)
    expect(canvas).to_have_attribute("data-frusta", "shown")
    # the flight hides the frusta and the path, and lasts as long as the shot (8 frames at 8 fps: 1 s), twice that
    # at half speed
    page.get_by_label("Frames per second").fill("8")
    expect(page.locator("#designer-caption")).to_have_attribute("data-path-fps", "8", timeout=10_000)
    for speed, seconds in (("1", 1.0), ("0.5", 2.0)):
        page.locator("#path-fly-speed").select_option(speed)
        canvas.evaluate("c => { delete c.dataset.flightMs; }")
        page.locator("#path-fly").click()
        expect(canvas).to_have_attribute("data-frusta", "hidden", timeout=5_000)
        if speed == "1":
            shots(page, "designer-flight")
        expect(canvas).to_have_attribute("data-flying", "false", timeout=20_000)
        expect(canvas).to_have_attribute("data-flight-ms", re.compile(r"\d+"))  # a whole flight, not stopped
        ms = int(canvas.get_attribute("data-flight-ms"))
        assert 1000 * seconds - 50 <= ms <= 1000 * seconds + 600, (speed, ms)
        expect(canvas).to_have_attribute("data-frusta", "shown")
    # the path's slider scrubs the flight: the view through its camera, the frusta hidden, until the overview
    page.locator("#path-scrub").evaluate("el => { el.value = '3'; el.dispatchEvent(new Event('input', {bubbles: true})); }")
    expect(canvas).to_have_attribute("data-view-frame", "3")
    expect(canvas).to_have_attribute("data-frusta", "hidden")
    seen = json.loads(canvas.get_attribute("data-view-position"))
    centre = [path["camera_path"][3]["camera_to_world"][k] for k in (3, 7, 11)]
    assert max(abs(a - b) for a, b in zip(seen, centre)) < 1e-4 * (1 + max(map(abs, centre))), (seen, centre)
    expect(page.locator("#path-scrub-at")).to_contain_text("camera 4 of 8")
    page.locator("#path-overview").click()
    expect(canvas).to_have_attribute("data-frusta", "shown")
    page.get_by_label("Frames per second").fill("30")  # the shot the test renders next, at the default rate
    expect(page.locator("#designer-caption")).to_have_attribute("data-path-fps", "30", timeout=10_000)
    shots(page, "designer")


def check_live_view(stack, key, page, shots, preview_id: str) -> None:
    """The designer plays the shot live from the run's baked geometry (WebGL): looking through each path camera it
    draws what the rasterised render drew for that camera (its view saved at the shot's size against the quick
    preview's frame of the same path: measured 25.4-26.5 dB over the path, 24.2-27.9 a camera; asked here: 24.5
    and none below 22.5, for the spread between training runs of 0.3 minutes; two rasterisers part at scattered
    pixels of this clip's fine noise texture); the flight's rate is `check_live_flight`'s, in the timed test."""
    import cv2
    import numpy as np

    from nsff_core.metrics import psnr

    status = page.locator("#live-status")
    expect(status).to_have_attribute("data-ready", "true", timeout=30_000)
    with stack.client(key) as c:
        rec = c.get(f"/v1/renders/{preview_id}").json()
        assert rec["result"]["renderer"] == "rasterised", rec["result"]
        index = c.get(f"/v1/scenes/{rec['scene_id']}/live.json").json()
        frames = [cv2.imdecode(np.frombuffer(c.get(f"/v1/renders/{preview_id}/frames/{i}.png").content, np.uint8),
                               cv2.IMREAD_COLOR) for i in range(8)]
    assert int(status.get_attribute("data-bytes")) == index["bytes"]
    expect(status).to_contain_text(f"{len(index['frames'])} frames at 160×90")
    scrub = page.locator("#path-scrub")
    between = []
    for i, rendered in enumerate(frames):
        scrub.evaluate(f"el => {{ el.value = '{i}'; el.dispatchEvent(new Event('input', {{bubbles: true}})); }}")
        with page.expect_download() as dl:
            page.locator("#view-save").click()
        drawn = cv2.imread(dl.value.path(), cv2.IMREAD_COLOR)
        assert drawn.shape == rendered.shape == (54, 96, 3), (drawn.shape, rendered.shape)
        between.append(float(psnr(drawn / 255.0, rendered / 255.0)))
    check_merged_index(page)
    print("live view against the rendered frames, path cameras 1-8: " + ", ".join(f"{b:.2f}" for b in between) +
          f" dB (mean {np.mean(between):.2f})")
    assert np.mean(between) >= 24.5 and min(between) >= 22.5, between
    shots(page, "designer-live")


def check_live_flight(page) -> None:
    """A flight through the designer's path is drawn live at every animation frame, at 15 frames a second or more
    as the page itself measures (in headless Chromium's software WebGL; timed: a training run on the other core
    took it from 28-31 to 14)."""
    status = page.locator("#live-status")
    expect(status).to_have_attribute("data-ready", "true", timeout=30_000)
    scrub = page.locator("#path-scrub")
    # looking through the last camera (the live view drawn once), then back to the overview
    scrub.evaluate("el => { el.value = '7'; el.dispatchEvent(new Event('input', {bubbles: true})); }")
    page.locator("#path-overview").click()
    # the flight at a camera every 1/4 s: drawn at every animation frame, between the cameras too
    page.get_by_label("Frames per second").fill("4")
    caption = page.locator("#designer-caption")
    expect(caption).to_have_attribute("data-path-fps", "4", timeout=10_000)
    canvas = page.locator("canvas.view3d")
    scrub.evaluate("el => { el.value = '7'; }")  # from the last camera a flight starts at the first
    canvas.evaluate("c => { delete c.dataset.liveFps; }")
    page.locator("#path-fly").click()
    expect(canvas).to_have_attribute("data-flying", "false", timeout=20_000)
    fps = float(canvas.get_attribute("data-live-fps"))
    print(f"live flight at 96x54: {fps} frames a second")
    assert fps >= 15, fps
    expect(status).to_contain_text("played live at")


def check_merged_index(page) -> None:
    """The page's static mesh (live_view.js gridIndex, merged) has the very faces of the render's
    (raster.merged_faces) for kept bits with whole blocks, broken ones and an odd grid's last row and column."""
    import numpy as np
    import torch

    from nsff_core.raster import merged_faces

    h, w = 9, 12
    rng = np.random.default_rng(5)
    kept = np.ones(2 * (h - 1) * (w - 1), dtype=bool)
    kept[rng.choice(len(kept), 6, replace=False)] = False  # most blocks whole, some broken
    bits = np.packbits(kept, bitorder="little")
    js = page.evaluate("""async ([bits, w, h]) => {
        const m = await import('/web/live_view.js');
        return Array.from(m.gridIndex(Uint8Array.from(bits), w, h, true)); }""", [bits.tolist(), w, h])
    expected = merged_faces(h, w, torch.from_numpy(kept))
    assert len(js) == 3 * len(expected) and len(expected) < 0.8 * kept.sum(), (len(js), len(expected))
    assert sorted(map(tuple, np.reshape(js, (-1, 3)).tolist())) == sorted(map(tuple, expected.tolist()))


def check_players_fit(stack, key, page, shots) -> None:
    """In a 1400x900 window, a portrait shot's player is wholly visible (no taller than 70% of the window), as
    the landscape one's is."""
    sid = page.url.rsplit("/", 1)[-1]
    with stack.client(key) as c:
        r = c.post(f"/v1/scenes/{sid}/renders", json={"preset": {"name": "bullet", "frames": 2, "width": 144,
                                                                   "height": 256}, "samples": 4, "textured": False,
                                                        "label": "portrait"})
        assert r.status_code == 202, r.text
    page.set_viewport_size({"width": 1400, "height": 900})
    portrait = page.locator(f"article.render[data-render='{r.json()['id']}']")
    expect(portrait).to_have_attribute("data-state", "ready", timeout=240_000)
    for v in page.locator("article.render video").all():
        v.evaluate("v => new Promise(r => v.readyState >= 1 ? r() : v.onloadedmetadata = () => r())")
        box = v.bounding_box()
        assert box["height"] <= 0.7 * 900 + 1 and box["width"] <= 1400, box
    assert portrait.locator("video").bounding_box()["height"] > 300  # fitted, not shrunk to a thumbnail
    portrait.scroll_into_view_if_needed()
    shots(page, "portrait-player")


def test_bad_key_rejected_upload_and_failed_job_say_why(stack, page, tmp_path, shots):
    sign_in(page, "bt_not-a-key")
    alert = page.locator("#signin-error")
    expect(alert).to_be_visible()
    expect(alert).to_contain_text("That key was not accepted")
    expect(alert).to_contain_text("not known")
    shots(page, "bad-key")

    key, _ = stack.create_key("web-errors")
    sign_in(page, key)
    notes = tmp_path / "notes.txt"
    notes.write_text("not a video at all\n" * 50)
    page.locator("input[name=clip]").set_input_files(str(notes))
    page.get_by_role("button", name="Upload").click()
    refused = page.locator("#upload-error")
    expect(refused).to_be_visible()
    expect(refused).to_contain_text("The upload was refused")
    expect(refused).to_contain_text("video")
    shots(page, "rejected-upload")

    page.locator("input[name=clip]").set_input_files(str(write_static_clip(tmp_path / "static.mp4")))
    page.get_by_role("button", name="Upload").click()
    expect(page).to_have_url(re.compile(r"#/scenes/scn_"), timeout=30_000)
    expect(page.get_by_role("heading", name="static", exact=True)).to_be_visible()  # unnamed: its file's name
    expect(page.locator(".title-row .badge")).to_have_text("failed", timeout=120_000)
    failure = page.locator("#scene-status [role=alert]")
    expect(failure).to_contain_text("Preparing the clip failed")
    expect(failure).to_contain_text("camera does not move")
    expect(failure).to_contain_text("upload it again")
    # nothing below offers what a failed scene cannot give
    expect(page.locator("#prepare-report")).to_have_text("None: the clip could not be prepared (the reason is above).")
    expect(page.locator(".renders")).to_have_text("No renders.")
    shots(page, "failed-job")
