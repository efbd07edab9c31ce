"""The shot designer's frozen moment as a studio sees it: clips uploaded to `bullettime serve`, trained, then the
scene page opened in headless Chromium; prints each moment's point count, payload size and the time from the
slider's release to the moment drawn, and writes screenshots of the designer.

    .venv/bin/python bench/designer.py [--clip PATH ...] [--synthetic] [--minutes 2] [--out bench/out/designer]

Default: ../shared/data/clips/skate.mp4 and the demo's synthetic clip. Needs Debian's chromium and playwright
(./bootstrap.sh test installs both). Run it alone: the times are the page's and the API's on this machine.
"""
from __future__ import annotations

import argparse
import re
import shutil
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bullettime.demo import follow, start_server, stop_server  # noqa: E402
from tests.test_web_page import ARGS, drawn_share  # noqa: E402

SLIDER = (0.2, 0.8)  # moments asked after the first (0.5, the designer's default)


def upload(client: httpx.Client, clip: Path, minutes: float) -> dict:
    with open(clip, "rb") as f:
        r = client.post("/v1/scenes", params={"name": clip.stem, "train_minutes": minutes}, content=f,
                        headers={"Content-Type": "video/mp4"})
    r.raise_for_status()
    return r.json()


def moment_figures(page) -> dict:
    s = page.locator("#moment-status")
    return {k: s.get_attribute(f"data-{k}") for k in ("points", "bytes", "ms", "time")}


def look(browser, url: str, key: str, scene: dict, out: Path) -> list[dict]:
    from playwright.sync_api import expect

    ctx = browser.new_context(viewport={"width": 1400, "height": 900})
    page = ctx.new_page()
    page.goto(url + "/")
    page.get_by_label("API key").fill(key)
    page.keyboard.press("Enter")
    page.goto(f"{url}/#/scenes/{scene['id']}")
    status = page.locator("#moment-status")
    expect(status).to_have_attribute("data-points", re.compile(r"\d+"), timeout=120_000)
    page.locator("#designer-title").scroll_into_view_if_needed()
    rows = [moment_figures(page) | {"asked": 0.5, "drawn_share": round(drawn_share(page, "canvas.view3d"), 3)}]
    page.locator("canvas.view3d").screenshot(path=str(out / f"{scene['name']}-0.50.png"))
    page.screenshot(path=str(out / f"{scene['name']}-page.png"), full_page=True)
    for t in SLIDER:
        before = status.get_attribute("data-time")
        page.locator("#path-time").evaluate(
            f"el => {{ el.value = '{t}'; el.dispatchEvent(new Event('input', {{bubbles: true}}));"
            " el.dispatchEvent(new Event('change', {bubbles: true})); }")
        page.wait_for_function(f"() => document.querySelector('#moment-status').dataset.time !== '{before}' && "
                               "!document.querySelector('#moment-status').hasAttribute('aria-busy')", timeout=60_000)
        rows.append(moment_figures(page) | {"asked": t})
        page.locator("canvas.view3d").screenshot(path=str(out / f"{scene['name']}-{t:.2f}.png"))
    ctx.close()
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clip", type=Path, action="append", help="a clip to upload (repeatable)")
    ap.add_argument("--no-synthetic", action="store_true", help="leave out the demo's synthetic clip")
    ap.add_argument("--minutes", type=float, default=2.0, help="training minutes per clip")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "designer")
    ap.add_argument("--reuse", type=Path, help="an earlier run's folder: look at its ready scenes again, no upload")
    a = ap.parse_args()
    from playwright.sync_api import sync_playwright

    from worker.connection import URL_FILE, connect
    from worker.records import Records

    out = a.reuse or a.out / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True, exist_ok=a.reuse is not None)
    clips = [] if a.reuse else a.clip or [ROOT.parent / "shared" / "data" / "clips" / "skate.mp4"]
    if not a.no_synthetic and not a.reuse:
        from nsff_core.synthetic import SyntheticConfig, generate

        generate(out / "synthetic", SyntheticConfig())
        clips.append((out / "synthetic" / "clip.mp4").rename(out / "synthetic" / "synthetic.mp4"))
    proc, url = start_server(out / "storage", out / "serve.log")
    try:
        records = Records(connect((out / "storage" / URL_FILE).read_text().split()[0]))
        key, _ = records.create_key(f"bench-{time.time_ns()}", tenant="bench") if a.reuse else records.create_key("bench")
        with httpx.Client(base_url=url, headers={"X-API-Key": key}, timeout=60) as c:
            scenes = [upload(c, clip, a.minutes) for clip in clips]
            scenes = [follow(c, f"/v1/scenes/{s['id']}", {"ready"}) for s in scenes]
            if a.reuse:  # the tenant's ready scenes, oldest first (the key is a new one of the same tenant)
                scenes = [s for s in reversed(c.get("/v1/scenes").json()["items"]) if s["state"] == "ready"]
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=shutil.which("chromium"), args=ARGS)
            print(f"{'scene':<12} {'asked':>5} {'frame t':>8} {'points':>8} {'MB':>6} {'release->drawn s':>17}")
            for s in scenes:
                for r in look(browser, url, key, s, out):
                    print(f"{s['name']:<12} {r['asked']:>5.2f} {float(r['time']):>8.3f} {int(r['points']):>8} "
                          f"{int(r['bytes']) / 1e6:>6.2f} {int(r['ms']) / 1000:>17.2f}"
                          + (f"   canvas drawn {100 * r['drawn_share']:.0f}%" if "drawn_share" in r else ""))
            browser.close()
    finally:
        stop_server(proc)
    print(f"screenshots: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
