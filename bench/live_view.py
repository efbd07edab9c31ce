"""The page's live view (issue 49) against the rasterised render it stands in for, in headless Chromium.

    .venv/bin/python bench/live_view.py RUN --scene-set room|studio [--sizes 256x144,512x288] [--views 8]

Serves the run's live-view data (run/sources/live, written when missing) and the page's own live_view.js to a
one-page harness, then for each size: the frozen orbit's views (bench/scenes.py) drawn by the page's WebGL and by
`baked_render` (PSNR between them, and each against the truth), and frames a second of a 3-second flight along
the orbit drawn at every animation frame, as the designer's flight draws. Chromium runs with software WebGL
(SwiftShader) on this CPU: a laptop's GPU is far faster. Run it alone on the machine.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

from scenes import masked_psnr, synthetic_scenes, view_set  # noqa: E402

from nsff_core.synthetic.config import SETS  # noqa: E402

ARGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-background-networking", "--no-first-run"]
HARNESS = """<!doctype html><canvas id=c width=%d height=%d></canvas><script type=module>
import * as THREE from './web/vendor/three-0.187.0.min.js';
import { LiveScene, parseLive } from './web/live_view.js';
const index = await (await fetch('live.json')).json();
const data = await (await fetch('live.bin')).arrayBuffer();
const renderer = new THREE.WebGLRenderer({ canvas: document.getElementById('c') });
const live = await new LiveScene(index, parseLive(index, data), renderer).ready();
const m = (rows) => new THREE.Matrix4().set(...rows);
window.draw = (views, w, h) => views.map((v) => Array.from(live.pixels(live.render(m(v.c2w), v.fov, v.time, w, h))));
window.fly = (views, w, h, seconds) => new Promise((done) => {
  let n = 0; const t0 = performance.now();
  const step = () => {
    const t = (performance.now() - t0) / 1000;
    if (t >= seconds) { done(n / t); return; }
    const x = t / seconds * (views.length - 1), i = Math.min(Math.floor(x), views.length - 2);
    const v = views[x - i < 0.5 ? i : i + 1];
    live.show(live.render(m(v.c2w), v.fov, v.time, w, h)); n++;
    requestAnimationFrame(step);
  };
  requestAnimationFrame(step);
});
window.ready = true;
</script>"""


def serve(folder: Path) -> tuple[ThreadingHTTPServer, str]:
    handler = partial(SimpleHTTPRequestHandler, directory=str(folder))
    handler.log_message = lambda *a: None
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=Path)
    p.add_argument("--scene-set", choices=SETS, required=True)
    p.add_argument("--sizes", default="256x144,512x288")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--out", type=Path, default=Path("/tmp/bullettime-live-bench"))
    a = p.parse_args()
    import cv2
    from playwright.sync_api import sync_playwright

    from nsff_core.files import read_json
    from nsff_core.images import write_rgb
    from nsff_core.novel_views import load_trained_model, render_view
    from nsff_core.sources import ensure_sources

    capture = synthetic_scenes(footage=False, set_name=a.scene_set)["capture"]
    model = load_trained_model(a.run)
    sources = ensure_sources(a.run, model)
    live = a.run / "sources" / "live"
    index = read_json(live / "live.json")
    shutil.rmtree(a.out, ignore_errors=True)
    a.out.mkdir(parents=True)
    (a.out / "web").symlink_to(ROOT / "service" / "web")
    shutil.copy(live / "live.json", a.out / "live.json")
    with open(a.out / "live.bin", "wb") as out:
        for f in index["frames"]:
            out.write((live / f["file"]).read_bytes())
    orbit = view_set(capture, "orbit")
    views = [orbit[i] for i in np.linspace(0, len(orbit) - 1, a.views).astype(int)]
    server, url = serve(a.out)
    rows = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=shutil.which("chromium"), args=ARGS)
        for size in a.sizes.split(","):
            w, h = (int(x) for x in size.split("x"))
            (a.out / "index.html").write_text(HARNESS % (w, h))
            page = browser.new_page(viewport={"width": w, "height": h})
            page.on("console", lambda m: print("page:", m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: print("page error:", e))
            page.goto(url + "/index.html")
            page.wait_for_function("window.ready === true", timeout=60_000)
            cams = [{"c2w": np.asarray(v["c2w"]).reshape(-1).tolist(), "time": float(v["time"]),
                     "fov": float(np.degrees(2 * np.arctan(h / 2 / v["intrinsics"].scaled(w, h).fy)))} for v in views]
            drawn = [np.array(d, np.uint8).reshape(h, w, 4)[..., :3] / 255.0 for d in page.evaluate(
                "([v, w, h]) => window.draw(v, w, h)", [cams, w, h])]
            fps = page.evaluate("([v, w, h]) => window.fly(v, w, h, 3)", [cams, w, h])
            between, live_truth, raster_truth = [], [], []
            for k, (v, img) in enumerate(zip(views, drawn)):
                intr = v["intrinsics"].scaled(w, h)
                ref = render_view(model, v["c2w"], intr, v["time"], sources=sources, renderer="rasterised")
                truth = cv2.resize(v["image"].astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
                one = np.ones((h, w), bool)
                between.append(masked_psnr(img, ref, one))
                live_truth.append(masked_psnr(img, truth, one))
                raster_truth.append(masked_psnr(ref, truth, one))
                if k in (0, len(views) // 2, len(views) - 1):
                    write_rgb(a.out / f"sheet_{size}_{k}.png", np.concatenate([truth, ref, img], 1))
            row = {"size": size, "fps": round(fps, 1), "between": round(float(np.mean(between)), 2),
                   "worst_between": round(float(np.min(between)), 2), "live_truth": round(float(np.mean(live_truth)), 2),
                   "raster_truth": round(float(np.mean(raster_truth)), 2), "bytes": index["bytes"]}
            rows.append(row)
            print(json.dumps(row), flush=True)
            page.close()
        browser.close()
    server.shutdown()
    (a.run / "live_bench.json").write_text(json.dumps(rows, indent=1))
    print(f"sheets (truth | rasterised | live): {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
