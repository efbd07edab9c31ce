// The shot designer: the scene frozen at the chosen moment (the trained run's coloured points, static and
// moving) with its captured cameras in 3D (three.js), the chosen camera path drawn over them and flown through,
// preset controls (bullet, slowmo, spiral, replay), path JSON download/upload, a quick low-resolution preview
// render and the full render.
import * as THREE from './vendor/three-0.187.0.min.js';
import { get, getBytes, getResponse } from './api.js';
import { duration, field, h, replace } from './dom.js';
import { LiveScene, parseLive } from './live_view.js';

const PREVIEW_FRAMES = 16; // a preview renders at most this many frames at a quarter of the size
const PREVIEW_SHORT_SIDE = 160;
const PREVIEW_SAMPLES = 4; // ... and with this many samples a ray (rfct-fast's own: 8)
const PRESET_HINTS = {
  bullet: 'time frozen at one moment while the camera sweeps across the views the clip saw',
  slowmo: 'the same sweep while time runs slowly from one moment to another',
  spiral: 'a loop around the average camera, time frozen',
  replay: 'the captured cameras at their own times',
};

// Line segments [a, b, ...] of a camera frustum: apex at the centre, image plane `size` in front (OpenGL: -z).
function frustum(c2w, fovDeg, aspect, size) {
  const y = size * Math.tan(THREE.MathUtils.degToRad(fovDeg) / 2);
  const x = y * aspect;
  const p = [[0, 0, 0], [-x, -y, -size], [x, -y, -size], [x, y, -size], [-x, y, -size], [0, 1.5 * y, -size]]
    .map(([a, b, c]) => new THREE.Vector3(a, b, c).applyMatrix4(c2w));
  const [o, bl, br, tr, tl, up] = p;
  return [o, bl, o, br, o, tr, o, tl, bl, br, br, tr, tr, tl, tl, bl, tl, up, up, tr];
}

function matrix(rows) { // 4x4 nested rows or 16 numbers, row-major (as transforms.json and camera paths store them)
  return new THREE.Matrix4().set(...rows.flat());
}

function timeColour(t) { return new THREE.Color().setHSL(0.62 - 0.62 * t, 0.85, 0.55); } // blue (0) -> red (1)

function segments(points, colours) {
  const g = new THREE.BufferGeometry().setFromPoints(points);
  g.setAttribute('color', new THREE.Float32BufferAttribute(colours.flatMap((c) => [c.r, c.g, c.b]), 3));
  return new THREE.LineSegments(g, new THREE.LineBasicMaterial({ vertexColors: true }));
}

// A preview's size: a quarter of the shot's, the aspect kept, at least PREVIEW_SHORT_SIDE px on its short side
// (smaller shows nothing to judge) but never above the shot's, even (H.264 needs it).
function previewSize(w, ht) {
  const s = Math.min(1, Math.max(0.25, PREVIEW_SHORT_SIDE / Math.min(w, ht)));
  return [Math.max(16, 2 * Math.round(w * s / 2)), Math.max(16, 2 * Math.round(ht * s / 2))];
}

// The frozen moment's blocks (GET /v1/scenes/{id}/moment: each b'BTM1', u8 layer, 3 zero bytes, u32 count, f32
// origin[3], f32 step[3], f32 time; i16 positions [N, 3]; u8 colours [N, 3]; parts padded to 4 bytes) as one
// point geometry per block: [{layer (0 static, 1 moving), time, geometry}], world = origin + step * (q + 32768).
export function parseMoment(buffer) {
  const dv = new DataView(buffer);
  const blocks = [];
  let at = 0;
  while (at < buffer.byteLength) {
    if (dv.getUint32(at, false) !== 0x42544d31) throw new Error(`not a frozen moment (byte ${at})`);
    const layer = dv.getUint8(at + 4), count = dv.getUint32(at + 8, true), time = dv.getFloat32(at + 36, true);
    const o = [0, 1, 2].map((k) => dv.getFloat32(at + 12 + 4 * k, true));
    const st = [0, 1, 2].map((k) => dv.getFloat32(at + 24 + 4 * k, true));
    at += 40;
    const q = new Int16Array(buffer, at, 3 * count);
    at += 6 * count + ((4 - (6 * count) % 4) % 4);
    const colour = new Uint8Array(buffer.slice(at, at + 3 * count));
    at += 3 * count + ((4 - (3 * count) % 4) % 4);
    const position = new Float32Array(3 * count);
    for (let i = 0; i < 3 * count; i++) position[i] = o[i % 3] + st[i % 3] * (q[i] + 32768);
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(position, 3));
    geometry.setAttribute('color', new THREE.BufferAttribute(colour, 3, true));
    blocks.push({ layer, time, geometry });
  }
  return blocks;
}

// [lo, hi] percentiles of one coordinate of many points: a robust box for framing the view
function spread(values, lo = 0.05, hi = 0.95) {
  const s = Float32Array.from(values).sort();
  return s.length ? [s[Math.floor(lo * (s.length - 1))], s[Math.floor(hi * (s.length - 1))]] : [0, 0];
}

function median(values) {
  const s = [...values].sort((a, b) => a - b);
  return s.length ? s[Math.floor(s.length / 2)] : 0;
}

class View3D {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true }); // throws without WebGL
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x10141b);
    this.camera = new THREE.PerspectiveCamera(50, 1, 0.001, 1000);
    this.controls = new THREE.OrbitControls(this.camera, canvas);
    this.controls.listenToKeyEvents(canvas); // arrow keys pan once the canvas has the focus
    this.controls.addEventListener('change', () => this.draw());
    this.path = null;
    this.moment = null;
    this.sparse = null;
    this.flight = null;
    this.resize = new ResizeObserver(() => this.fit());
    this.resize.observe(canvas);
  }

  fit() {
    const w = this.canvas.clientWidth, hgt = this.canvas.clientHeight;
    if (!w || !hgt) return;
    this.renderer.setSize(w, hgt, false);
    this.camera.aspect = w / hgt;
    this.camera.updateProjectionMatrix();
    this.draw();
  }

  draw() {
    if (this.through && this.live) this.lookThrough(this.through.cp, this.through.i);
    else this.renderer.render(this.scene, this.camera);
  }

  // The scene's live view (live_view.js): from now on a view through a path camera is drawn from it, textured
  // as the render draws it, instead of the frozen moment's points.
  setLive(live) {
    this.live = live;
    if (this.through) this.lookThrough(this.through.cp, this.through.i);
  }

  // The live picture's size: the shot's, fitted into the canvas's drawing buffer (never larger than the shot).
  liveSize(cp) {
    const [w, ht] = cp.render_width && cp.render_height ? [cp.render_width, cp.render_height] : this.live.index.size;
    const b = this.renderer.getDrawingBufferSize(new THREE.Vector2());
    const s = Math.min(1, b.x / w, b.y / ht);
    return [Math.max(2, Math.round(w * s)), Math.max(2, Math.round(ht * s))];
  }

  // The live view through c2w (Matrix4) with vertical fov (degrees) at time t, shown in the canvas.
  drawLive(c2w, fov, t, cp) {
    const [w, ht] = this.liveSize(cp);
    this.live.show(this.live.render(c2w, fov, t, w, ht));
    this.liveDraws = (this.liveDraws || 0) + 1;
  }

  // Captured cameras (grey frustums) and the scene's sparse points; frames the view on them (`frame`).
  setCapture(cams, points) {
    this.cams = cams;
    this.centres = cams.map((c) => new THREE.Vector3().setFromMatrixPosition(c.m));
    this.up = cams.reduce((u, c) => u.add(new THREE.Vector3().setFromMatrixColumn(c.m, 1)), new THREE.Vector3())
      .normalize();
    const pos = points?.getAttribute('position');
    if (pos && pos.count) {
      this.sparse = new THREE.Points(points, new THREE.PointsMaterial({ size: 3, sizeAttenuation: false,
        vertexColors: points.hasAttribute('color'), color: points.hasAttribute('color') ? 0xffffff : 0xb0b8c4 }));
      this.scene.add(this.sparse);
    }
    this.frame(pos);
  }

  // The view on the scene as the clip saw it: from a little behind and above the mean captured camera, looking at
  // the points' median, the capture's up direction up (a bounding box would be set by a far background and leave
  // the subject a speck); frustums sized to the cameras' spacing and the scene, so they read at this zoom.
  frame(pos) {
    const cams = this.cams, centres = this.centres;
    const k = pos && pos.count ? Math.min(pos.count, 20000) : 0;
    const pts = Array.from({ length: k }, (_, i) => new THREE.Vector3().fromBufferAttribute(pos, Math.floor(i * pos.count / k)));
    const target = pts.length ? new THREE.Vector3(median(pts.map((v) => v.x)), median(pts.map((v) => v.y)),
      median(pts.map((v) => v.z)))
      : centres.reduce((a, c) => a.add(c), new THREE.Vector3()).divideScalar(centres.length);
    const depth = Math.max(1e-3, median(centres.map((c) => c.distanceTo(target))));
    const radius = Math.max(spread(pts.map((p) => p.distanceTo(target)), 0, 0.95)[1], 2 * depth);
    const steps = centres.slice(1).map((c, i) => c.distanceTo(centres[i]));
    const gap = steps.length ? median(steps) : 0;
    this.size = Math.min(0.1 * depth, Math.max(2 * gap, 0.04 * depth));
    if (this.frusta) { this.scene.remove(this.frusta); this.frusta.geometry.dispose(); }
    const lines = cams.flatMap((c) => frustum(c.m, c.fov, c.aspect, this.size));
    this.frusta = segments(lines, lines.map(() => new THREE.Color(0x8893a5)));
    this.frusta.visible = !this.through;
    this.scene.add(this.frusta);
    const view = cams.reduce((d, c) => d.add(new THREE.Vector3().setFromMatrixColumn(c.m, 2)), new THREE.Vector3());
    if (view.lengthSq() < 1e-12) view.set(0, 0, 1);
    view.normalize(); // cameras look down -z: +z points back, behind them
    this.camera.up.copy(this.up.lengthSq() ? this.up : new THREE.Vector3(0, 1, 0));
    // from behind the mean camera, a little above it: the clip's own view of the scene, the cameras in front
    const mean = centres.reduce((a, c) => a.add(c), new THREE.Vector3()).divideScalar(centres.length);
    this.camera.position.copy(mean).addScaledVector(view, 0.6 * depth).addScaledVector(this.camera.up, 0.2 * depth);
    this.camera.near = radius * 1e-3;
    this.camera.far = radius * 1e3;
    this.controls.target.copy(target);
    this.controls.update();
    this.home = { position: this.camera.position.clone(), target: target.clone(), fov: this.camera.fov };
    this.fit();
  }

  // The frozen moment's layers replace the sparse points (the moving subject's drawn larger, so it stands out
  // among the static points); the first moment also refits the view to its static points.
  setMoment(blocks) {
    const first = !this.moment;
    if (this.moment) {
      this.scene.remove(this.moment);
      this.moment.traverse((o) => { o.geometry?.dispose(); o.material?.dispose(); });
    }
    this.moment = new THREE.Group();
    for (const b of blocks) {
      this.moment.add(new THREE.Points(b.geometry, new THREE.PointsMaterial({ size: b.layer === 1 ? 3.5 : 2,
        sizeAttenuation: false, vertexColors: true })));
    }
    this.scene.add(this.moment);
    if (this.sparse) this.sparse.visible = false;
    const still = blocks.find((b) => b.layer === 0);
    if (first && this.cams && still) this.frame(still.geometry.getAttribute('position'));
    if (this.through) this.lookThrough(this.through.cp, this.through.i); // a scrubbed view stays where it was
    else this.draw();
  }

  // The view through path camera i, the frusta and the path line hidden (they would cross it): what the shot's
  // frame i will show. The orbit controls wait until land().
  lookThrough(cp, i) {
    const c = cp.camera_path[i];
    this.controls.enabled = false;
    this.overlays(false);
    this.camera.matrix.copy(matrix(c.camera_to_world));
    this.camera.matrix.decompose(this.camera.position, this.camera.quaternion, this.camera.scale);
    this.camera.fov = c.fov ?? this.home.fov;
    this.camera.updateProjectionMatrix();
    this.through = { cp, i };
    if (this.live) this.drawLive(this.camera.matrix, this.camera.fov, c.render_time ?? 0.5, cp);
    else this.renderer.render(this.scene, this.camera);
  }

  // The live view between path cameras i and i + 1, the share f of the way (position and time linear, the
  // rotation spherical): a flight drawn at every animation frame, not only at the shot's own frames.
  drawBetween(cp, i, f) {
    const a = cp.camera_path[i], b = cp.camera_path[Math.min(i + 1, cp.camera_path.length - 1)];
    const [pa, qa, pb, qb, s] = [new THREE.Vector3(), new THREE.Quaternion(), new THREE.Vector3(),
      new THREE.Quaternion(), new THREE.Vector3()];
    matrix(a.camera_to_world).decompose(pa, qa, s);
    matrix(b.camera_to_world).decompose(pb, qb, s);
    const m = new THREE.Matrix4().compose(pa.lerp(pb, f), qa.slerp(qb, f), new THREE.Vector3(1, 1, 1));
    const fov = (a.fov ?? this.home.fov) * (1 - f) + (b.fov ?? this.home.fov) * f;
    this.drawLive(m, fov, (a.render_time ?? 0.5) * (1 - f) + (b.render_time ?? 0.5) * f, cp);
  }

  overlays(on) {
    for (const o of [this.frusta, this.path]) if (o) o.visible = on;
    this.canvas.dataset.frusta = on ? 'shown' : 'hidden';
  }

  // Flies the view through the path's cameras from camera `from`, at the shot's own pace times `speed` (each
  // camera held for 1 / (fps * speed) s, so the flight lasts as long as the shot does at speed 1), then back to
  // the orbit view; onFrame(i, position) after each camera shown. With the live view every animation frame is
  // drawn, between the cameras too. A second call stops a flight under way.
  fly(cp, { from = 0, speed = 1, onFrame, onEnd } = {}) {
    if (this.flight) { this.land(); return; }
    const n = cp.camera_path.length, rate = (cp.fps || 30) * speed;
    const t0 = performance.now() - from / rate * 1000;
    let shown = -1;
    const step = () => {
      if (!this.flight) return;
      const i = Math.floor((performance.now() - t0) / 1000 * rate);
      if (i >= n) { // the last camera always shown, however slow the frames
        if (shown !== n - 1) { this.lookThrough(cp, n - 1); onFrame?.(n - 1, this.camera.position); }
        this.flight.done = true;
        this.land();
        return;
      }
      if (i !== shown) { this.lookThrough(cp, i); shown = i; onFrame?.(i, this.camera.position); }
      else if (this.live) this.drawBetween(cp, i, (performance.now() - t0) / 1000 * rate - i);
      this.flight.raf = requestAnimationFrame(step);
    };
    this.liveDraws = 0;
    this.flight = { raf: requestAnimationFrame(step), onEnd, from, started: t0 + from / rate * 1000 };
  }

  // Back to the orbit view (from a flight or a look through one camera); onEnd(ms, whole) gets the flight's
  // length and whether it flew the whole path.
  land() {
    const flight = this.flight;
    this.flight = null;
    this.through = null;
    if (flight) cancelAnimationFrame(flight.raf);
    if (this.home) { // before the capture is framed there is no overview to go back to
      this.camera.position.copy(this.home.position);
      this.camera.fov = this.home.fov;
      this.camera.updateProjectionMatrix();
      this.controls.target.copy(this.home.target);
      this.controls.update();
    }
    this.controls.enabled = true;
    this.overlays(true);
    this.draw();
    flight?.onEnd?.(performance.now() - flight.started, flight.done === true && flight.from === 0, this.liveDraws);
  }

  // The render path: a line through its centres and a frustum every few cameras, coloured by render time.
  setPath(cp) {
    if (this.path) { this.scene.remove(this.path); this.path.traverse((o) => o.geometry?.dispose()); }
    this.path = new THREE.Group();
    const cams = cp.camera_path;
    const ms = cams.map((c) => matrix(c.camera_to_world));
    const colours = cams.map((c) => timeColour(c.render_time ?? 0));
    const centres = ms.map((m) => new THREE.Vector3().setFromMatrixPosition(m));
    const line = new THREE.BufferGeometry().setFromPoints(centres);
    line.setAttribute('color', new THREE.Float32BufferAttribute(colours.flatMap((c) => [c.r, c.g, c.b]), 3));
    this.path.add(new THREE.Line(line, new THREE.LineBasicMaterial({ vertexColors: true })));
    const every = Math.max(1, Math.ceil(cams.length / 24));
    const pts = [], cols = [];
    cams.forEach((c, i) => {
      if (i % every && i !== cams.length - 1) return;
      const seg = frustum(ms[i], c.fov, c.aspect || cp.render_width / cp.render_height, 0.8 * (this.size || 0.1));
      pts.push(...seg);
      cols.push(...seg.map(() => colours[i]));
    });
    this.path.add(segments(pts, cols));
    this.path.visible = !this.through;
    this.scene.add(this.path);
    this.draw();
  }

  dispose() {
    this.land();
    this.live?.dispose();
    this.resize.disconnect();
    this.controls.dispose();
    this.scene.traverse((o) => { o.geometry?.dispose(); o.material?.dispose(); });
    this.renderer.dispose();
  }
}

// The capture's sweep: the widest angle between two captured cameras' optical axes (degrees).
function sweptDegrees(cams) {
  const axes = cams.map((c) => new THREE.Vector3().setFromMatrixColumn(c.m, 2).normalize());
  let widest = 0;
  for (let i = 0; i < axes.length; i++) {
    for (let j = i + 1; j < axes.length; j++) widest = Math.max(widest, axes[i].angleTo(axes[j]));
  }
  return THREE.MathUtils.radToDeg(widest);
}

// The captured cameras of a transforms.json: [{m: Matrix4 c2w, fov: vertical degrees, aspect, time}].
function capturedCameras(t) {
  return t.frames.map((f) => {
    const fl = f.fl_y ?? t.fl_y, hh = f.h ?? t.h, ww = f.w ?? t.w;
    return { m: matrix(f.transform_matrix), fov: THREE.MathUtils.radToDeg(2 * Math.atan(hh / (2 * fl))),
      aspect: ww / hh, time: f.time };
  });
}

async function loadPoints(url) { // the sparse SfM points, shown until the frozen moment has loaded
  try {
    return new THREE.PLYLoader().parse(await getBytes(url));
  } catch (err) {
    if (err.status === 404) return null; // a scene without points is drawn with its cameras alone
    throw err;
  }
}

function slider(name, value, props = {}) {
  const input = h('input', { type: 'range', name, min: 0, max: 1, step: 0.01, value, ...props });
  const out = h('output', { for: props.id }, value);
  input.addEventListener('input', () => { out.textContent = input.value; });
  return [input, out];
}

export function shotDesigner(slot, scene, submit) {
  const canvas = h('canvas', { class: 'view3d', tabindex: 0, role: 'img',
    'aria-label': '3D view of the captured cameras, the scene points and the shot path: drag to orbit, scroll to zoom, arrow keys to pan' });
  const caption = h('p', { class: 'caption', id: 'designer-caption', 'aria-live': 'polite' }, 'Loading the cameras…');
  const legend = h('p', { class: 'caption' }, 'The scene frozen at the chosen moment, from your clip\'s pixels on the ' +
    'trained depth. Grey: the captured cameras. The path is coloured by time: blue at the start of the clip, green ' +
    'in the middle, red at the end.');
  const momentStatus = h('p', { class: 'caption', id: 'moment-status', 'aria-live': 'polite' }, '');
  const span = h('p', { class: 'caption', id: 'designer-span' }, '');
  const flyButton = h('button', { type: 'button', id: 'path-fly', disabled: true }, '▶ Look through the path');
  const flySpeed = h('select', { id: 'path-fly-speed', 'aria-label': 'Flight speed' },
    h('option', { value: '1', selected: true }, 'at the shot\'s speed'), h('option', { value: '0.5' }, 'half speed'),
    h('option', { value: '0.25' }, 'quarter speed'));
  const scrub = h('input', { type: 'range', id: 'path-scrub', min: 0, max: 0, step: 1, value: 0, disabled: true,
    'aria-label': 'Look through one camera of the path' });
  const scrubOut = h('output', { for: 'path-scrub', id: 'path-scrub-at' }, '');
  const overview = h('button', { type: 'button', id: 'path-overview', hidden: true }, 'Back to the overview');
  const saveView = h('button', { type: 'button', id: 'view-save', hidden: true }, 'Save this view (PNG, the shot\'s size)');
  const liveStatus = h('p', { class: 'caption', id: 'live-status', 'aria-live': 'polite' }, '');
  const alert = h('p', { class: 'alert', role: 'alert', id: 'designer-error', hidden: true });

  const preset = h('select', { name: 'preset', id: 'path-preset' },
    Object.keys(PRESET_HINTS).map((v) => h('option', { value: v }, v)));
  const presetHint = h('small', { id: 'path-preset-hint' }, PRESET_HINTS.bullet);
  preset.setAttribute('aria-describedby', 'path-preset-hint');
  const [time, timeOut] = slider('time', 0.5, { id: 'path-time' });
  const [timeEnd, timeEndOut] = slider('time_end', 0.75, { id: 'path-time-end' });
  const [extend, extendOut] = slider('extend', 0, { id: 'path-extend' }); // the API's default: only the seen views
  const frames = h('input', { type: 'number', name: 'frames', id: 'path-frames', min: 1, max: 2000, step: 1, value: 60 });
  const fps = h('input', { type: 'number', name: 'fps', id: 'path-fps', min: 1, max: 240, step: 'any', value: 30 });
  const width = h('input', { type: 'number', name: 'width', id: 'path-width', min: 16, max: 4096, step: 2,
    placeholder: 'scene width' });
  const height = h('input', { type: 'number', name: 'height', id: 'path-height', min: 16, max: 4096, step: 2,
    placeholder: 'scene height' });
  const timeEndField = field('Time at the end (ramp)', h('span', { class: 'slider' }, timeEnd, timeEndOut),
    'slowmo: time runs from the moment above to this one');
  const presetControls = h('fieldset', { class: 'grid' }, h('legend', {}, 'Preset path'),
    h('div', { class: 'field' }, h('label', { for: 'path-preset' }, 'Preset'), preset, presetHint),
    field('Frozen moment (0 = start of the clip, 1 = end)', h('span', { class: 'slider' }, time, timeOut)),
    timeEndField,
    field('Sweep past the seen views', h('span', { class: 'slider' }, extend, extendOut),
      'bullet, slowmo: 0 keeps to the angles the clip saw (grey cameras); more adds that share of them at each ' +
      'end, where the scene was never seen and renders streak'),
    field('Frames', frames), field('Frames per second', fps), field('Width (px)', width), field('Height (px)', height));

  // how the frames are coloured and how large: the clip's own frames textured onto the trained geometry (the
  // default), or the fields' colours alone; the working size, or the clip's own (offered once the cameras say it)
  const textured = h('input', { type: 'checkbox', name: 'textured', id: 'render-textured', checked: true });
  // the server's answer for each named size, from the prepared clip (the clip's own is capped there)
  const sizes = scene.prepare?.render_sizes;
  const named = (n, what) => (sizes ? `${what}, ${sizes[n][0]}×${sizes[n][1]}` : what);
  const size = h('select', { name: 'size', id: 'render-size' },
    h('option', { value: 'source', selected: true }, named('source', 'the clip\'s own size')),
    h('option', { value: 'working' }, named('working', 'the working size (quicker)')),
    h('option', { value: '' }, 'the width and height above (a path JSON\'s own)'));
  const sizeHint = h('small', { id: 'render-size-hint' }, '');
  const estimate = h('small', { id: 'render-estimate' }, '');
  const renderOptions = h('fieldset', { class: 'grid' }, h('legend', {}, 'Render'),
    h('div', { class: 'field' }, h('label', { for: 'render-textured' }, textured,
      ' Colours from your clip\'s frames (sharp; untick for the trained fields\' colours alone, softer)')),
    h('div', { class: 'field' }, h('label', { for: 'render-size' }, 'Size'), size, sizeHint, estimate));

  const uploadInput = h('input', { type: 'file', accept: '.json,application/json', id: 'path-upload', hidden: true });
  const custom = h('p', { class: 'notice', hidden: true });
  const previewButton = h('button', { type: 'button', id: 'preview-render' }, 'Quick preview (low resolution)');
  const renderButton = h('button', { type: 'button', id: 'full-render', class: 'primary' }, 'Render');
  const controls = h('div', { class: 'designer-controls' }, presetControls, custom, renderOptions,
    h('div', { class: 'actions' },
      h('button', { type: 'button', id: 'path-download', onclick: download }, 'Download path JSON'),
      h('button', { type: 'button', onclick: () => uploadInput.click() }, 'Upload path JSON'), uploadInput),
    h('div', { class: 'actions' }, previewButton, renderButton));
  slot.append(h('div', { class: 'designer' }, h('div', { class: 'view-wrap' }, canvas,
    h('div', { class: 'actions' }, flyButton, flySpeed, overview, saveView),
    h('div', { class: 'slider flight' }, scrub, scrubOut), liveStatus, momentStatus, caption, span, legend), controls),
  alert);

  let view = null;
  let current = null; // the camera path shown (and posted), nerfstudio JSON
  let uploaded = null; // a path the user uploaded replaces the preset
  let timer = null;
  let counts = '';
  let latest = scene;

  try { view = new View3D(canvas); } catch (e) {
    canvas.replaceWith(h('p', { class: 'notice' }, 'The 3D view needs WebGL, which this browser has turned off; ' +
      'the path controls and renders still work.'));
  }

  function spec() {
    const s = { name: preset.value, frames: Number(frames.value) || 60, fps: Number(fps.value) || 30,
      time: Number(time.value), extend: Number(extend.value) };
    if (preset.value === 'slowmo') s.time_end = Number(timeEnd.value);
    if (width.value) s.width = Number(width.value);
    if (height.value) s.height = Number(height.value);
    return s;
  }

  function showError(err) {
    alert.textContent = err.message;
    alert.hidden = false;
  }

  function show(cp, what) {
    current = cp;
    view?.setPath(cp);
    const t = cp.camera_path.map((c) => c.render_time);
    const sweep = !uploaded && ['bullet', 'slowmo'].includes(preset.value)
      ? (Number(extend.value) ? `, sweeping ${Math.round(100 * Number(extend.value))}% past the seen views at each end`
        : ', within the seen views') : '';
    caption.textContent = `${counts} · ${what}: ${cp.camera_path.length} cameras, ${cp.render_width}×${cp.render_height}, ` +
      `time ${Math.min(...t).toFixed(2)}–${Math.max(...t).toFixed(2)}${sweep}`;
    caption.dataset.pathCameras = cp.camera_path.length;
    caption.dataset.path = what;
    caption.dataset.pathFps = cp.fps;
    // a flight under way ends on the path it started; a view through one camera looks through the new path's
    scrub.max = cp.camera_path.length - 1;
    scrub.disabled = flyButton.disabled = !view;
    if (view?.through && !view.flight) {
      const i = Math.min(Number(scrub.value), cp.camera_path.length - 1);
      view.lookThrough(cp, i);
      at(i);
    } else if (!view?.flight) { scrub.value = 0; scrubOut.textContent = ''; }
  }

  async function refreshPath() {
    timeEndField.hidden = preset.value !== 'slowmo';
    presetHint.textContent = PRESET_HINTS[preset.value];
    if (uploaded) return;
    try {
      const s = spec();
      const cp = await get(`/v1/scenes/${scene.id}/paths/${s.name}`, { ...s, name: undefined });
      alert.hidden = true;
      // the same path again (a field left, a slider back): nothing redrawn, a flight under way goes on
      if (caption.dataset.path === `${s.name} path` && JSON.stringify(cp) === JSON.stringify(current)) return;
      show(cp, `${s.name} path`);
    } catch (err) { showError(err); }
  }

  function schedule() { clearTimeout(timer); timer = setTimeout(refreshPath, 200); showEstimate(); }
  size.addEventListener('change', showEstimate);
  // a width or height typed above is the size asked for; cleared, the clip's own again
  function sizeFromInputs() { size.value = width.value || height.value ? '' : 'source'; }
  for (const input of [width, height]) input.addEventListener('input', sizeFromInputs);
  textured.addEventListener('change', showEstimate);
  presetControls.addEventListener('input', schedule);
  presetControls.addEventListener('change', schedule);

  // The frozen moment at the slider's time: reloaded 250 ms after the slider stops (at once on release); an
  // answer overtaken by a newer request is dropped. Its status says how long from release to drawn.
  let momentSeq = 0, momentTimer = null, asked = 0, momentLink = scene.links.moment;
  async function loadMoment() {
    if (!view || !momentLink) return;
    const seq = ++momentSeq, t = Number(time.value);
    momentStatus.textContent = `Loading the moment at ${t.toFixed(2)}…`;
    momentStatus.setAttribute('aria-busy', 'true');
    momentStatus.classList.add('busy');
    try {
      const res = await getResponse(momentLink, { time: t });
      const data = await res.arrayBuffer();
      if (seq !== momentSeq) return;
      const blocks = parseMoment(data);
      view.setMoment(blocks);
      await new Promise((r) => requestAnimationFrame(r));
      if (seq !== momentSeq) return;
      const ms = Math.round(performance.now() - asked);
      const n = blocks.reduce((k, b) => k + b.geometry.getAttribute('position').count, 0);
      const at = Number(res.headers.get('X-Moment-Time'));
      momentStatus.textContent = `Frozen at ${at.toFixed(3)}: ${n.toLocaleString('en')} ` +
        `points, ${(data.byteLength / 1e6).toFixed(1)} MB, drawn in ${(ms / 1000).toFixed(1)} s`;
      Object.assign(momentStatus.dataset, { points: n, time: at, bytes: data.byteLength, ms });
    } catch (err) {
      if (seq === momentSeq) momentStatus.textContent = `The frozen moment could not be loaded: ${err.message}`;
    } finally {
      if (seq === momentSeq) { momentStatus.removeAttribute('aria-busy'); momentStatus.classList.remove('busy'); }
    }
  }
  function momentSoon(delay) {
    clearTimeout(momentTimer);
    asked = performance.now();
    momentTimer = setTimeout(loadMoment, delay);
  }
  time.addEventListener('input', () => momentSoon(250));
  time.addEventListener('change', () => momentSoon(0));

  // The flight at the shot's pace (or slower), from the slider's camera; the slider follows it and, dragged, shows
  // the view through its camera. The canvas's data-flight-ms says how long the last whole flight lasted.
  function at(i, cp = current) { // cp: the path flown (a flight keeps its own when the form changes the path)
    scrub.value = i;
    const t = cp.camera_path[i].render_time;
    scrubOut.textContent = `camera ${i + 1} of ${cp.camera_path.length}, ${(i / (cp.fps || 30)).toFixed(2)} s` +
      `${typeof t === 'number' ? `, time ${t.toFixed(2)}` : ''}`;
    canvas.dataset.viewFrame = i;
    canvas.dataset.viewPosition = JSON.stringify(view.camera.position.toArray());
  }
  function landed(ms, whole, draws) {
    flyButton.textContent = '▶ Look through the path';
    canvas.dataset.flying = 'false';
    overview.hidden = saveView.hidden = true;
    if (whole) canvas.dataset.flightMs = Math.round(ms);
    if (whole && view.live && draws) { // the frames the page drew a second while flying: what a studio sees
      const fps = draws / (ms / 1000);
      canvas.dataset.liveFps = fps.toFixed(1);
      liveStatus.textContent = `${liveText} · played live at ${Math.round(fps)} frames a second`;
    }
  }
  flyButton.addEventListener('click', () => {
    if (!current || !view) return;
    if (view.flight) { view.land(); return; }
    const last = current.camera_path.length - 1;
    const from = Number(scrub.value) < last ? Number(scrub.value) : 0;
    flyButton.textContent = '■ Stop';
    canvas.dataset.flying = 'true';
    overview.hidden = true;
    const flown = current;
    view.fly(flown, { from, speed: Number(flySpeed.value), onFrame: (i) => at(i, flown), onEnd: landed });
  });
  scrub.addEventListener('input', () => {
    if (!current || !view) return;
    if (view.flight) { const f = view.flight; view.flight = null; cancelAnimationFrame(f.raf); landed(0, false); }
    view.lookThrough(current, Number(scrub.value));
    at(Number(scrub.value));
    overview.hidden = false;
    saveView.hidden = !view.live;
  });
  overview.addEventListener('click', () => {
    view?.land();
    overview.hidden = saveView.hidden = true;
    scrubOut.textContent = '';
  });

  // The view through the slider's camera at the shot's own size, as a PNG: what the render will give for it.
  saveView.addEventListener('click', () => {
    if (!current || !view?.live) return;
    const i = Number(scrub.value), c = current.camera_path[i];
    const [w, ht] = current.render_width && current.render_height ? [current.render_width, current.render_height]
      : view.live.index.size;
    const out = view.live.render(matrix(c.camera_to_world), c.fov ?? view.home.fov, c.render_time ?? 0.5, w, ht);
    const rgba = view.live.pixels(out);
    view.draw(); // the canvas's own picture again
    const pic = h('canvas', { width: w, height: ht });
    pic.getContext('2d').putImageData(new ImageData(new Uint8ClampedArray(rgba.buffer), w, ht), 0, 0);
    pic.toBlob((blob) => {
      const a = h('a', { href: URL.createObjectURL(blob), download: `${scene.name || scene.id}-camera-${i + 1}.png` });
      a.click();
      setTimeout(() => URL.revokeObjectURL(a.href), 1000);
    }, 'image/png');
  });

  // The live view: the run's baked geometry and frames (once, when training has ended), drawn whenever the view
  // looks through the path. Its status says what was sent and how long it took to come up.
  let liveLink = scene.links.live, liveText = '', liveAsked = false;
  async function loadLive() {
    if (!view || !liveLink || liveAsked) return;
    liveAsked = true;
    const t0 = performance.now();
    liveStatus.textContent = 'Loading the live view…';
    try {
      const index = await get(liveLink);
      const data = await getBytes(index.links.frames);
      const live = await new LiveScene(index, parseLive(index, data), view.renderer).ready();
      view.setLive(live);
      const [w, ht] = index.size;
      liveText = `Live view: ${index.frames.length} frames at ${w}×${ht}, ${(data.byteLength / 1e6).toFixed(1)} MB, ` +
        `ready in ${((performance.now() - t0) / 1000).toFixed(1)} s; look through the path to see the shot as it ` +
        'will render';
      liveStatus.textContent = liveText;
      Object.assign(liveStatus.dataset, { frames: index.frames.length, bytes: data.byteLength, ready: 'true' });
    } catch (err) {
      liveStatus.textContent = `The live view could not be loaded (${err.message}); the frozen moment's points stand ` +
        'in for it';
    }
  }

  function download() {
    if (!current) return;
    const a = h('a', { href: URL.createObjectURL(new Blob([JSON.stringify(current, null, 2)], { type: 'application/json' })),
      download: `${scene.name || scene.id}-camera-path.json` });
    a.click();
    setTimeout(() => URL.revokeObjectURL(a.href), 1000);
  }

  uploadInput.addEventListener('change', async () => {
    const f = uploadInput.files[0];
    uploadInput.value = '';
    if (!f) return;
    try {
      const cp = JSON.parse(await f.text());
      if (!Array.isArray(cp?.camera_path) || !cp.camera_path.length || !cp.camera_path.every((c) =>
        Array.isArray(c.camera_to_world) && c.camera_to_world.length === 16)) {
        throw new Error(`${f.name} is not a nerfstudio camera path: it needs a camera_path list whose cameras each ` +
          'have camera_to_world (16 numbers)');
      }
      uploaded = cp;
      size.value = '';
      presetControls.disabled = true;
      replace(custom, `Using ${f.name} (${cp.camera_path.length} cameras). `,
        h('button', { type: 'button', onclick: () => { uploaded = null; sizeFromInputs(); custom.hidden = true; presetControls.disabled = false; refreshPath(); } },
          'Back to presets'));
      custom.hidden = false;
      alert.hidden = true;
      show(cp, f.name);
    } catch (err) {
      showError(new Error(err instanceof SyntaxError ? `${f.name} is not valid JSON (${err.message})` : err.message));
    }
  });

  // A preview: the same shot at a quarter of the size, at most PREVIEW_FRAMES frames, PREVIEW_SAMPLES a ray.
  // The shot's (width, height) as the server will size it: the size menu's, else the width and height above,
  // else the path's own (a preset without them: the clip's own).
  function shotSize() {
    if (uploaded && !size.value) return [uploaded.render_width, uploaded.render_height];
    if (size.value && sizes) return sizes[size.value];
    const s = spec();
    if (s.width || s.height) return [s.width || current?.render_width || scene_w, s.height || current?.render_height || scene_h];
    return sizes ? sizes.source : [scene_w, scene_h];
  }

  // What the shot will take: its megapixels at the seconds a textured one took when the scene was scored, plus
  // what the scene's latest render spent besides its frames (start-up, packing, storing) once one has run
  function showEstimate() {
    const rate = latest.train?.render_s_per_megapixel, overhead = latest.render_overhead_s;
    const n = uploaded ? uploaded.camera_path.length : spec().frames;
    const [w, ht] = shotSize();
    const seconds = rate ? n * w * ht / 1e6 * rate + (overhead ?? 0) : null;
    estimate.dataset.seconds = seconds === null ? '' : String(seconds);
    estimate.textContent = rate && textured.checked ? ` The shot, ${n} frames at ${w}×${ht}: about ` +
      `${duration(seconds)} to render (this server took ${rate.toFixed(2)} s a textured megapixel when it ` +
      `finished training the scene${typeof overhead === 'number' ? `, and ${overhead.toFixed(1)} s to start and ` +
        'store its last render' : ', and takes a few seconds more to start'}).` : '';
  }

  function previewRequest() {
    if (!uploaded) {
      const s = spec();
      const [w, ht] = shotSize();
      const [pw, ph] = previewSize(w, ht);
      return { preset: { ...s, frames: Math.min(s.frames, PREVIEW_FRAMES), width: pw, height: ph }, label: 'preview',
        samples: PREVIEW_SAMPLES };
    }
    const n = uploaded.camera_path.length, k = Math.min(n, PREVIEW_FRAMES);
    const pick = Array.from({ length: k }, (_, i) => uploaded.camera_path[Math.round(i * (n - 1) / Math.max(1, k - 1))]);
    const [pw, ph] = previewSize(...shotSize());
    return { camera_path: { ...uploaded, camera_path: pick, render_width: pw, render_height: ph }, label: 'preview',
      samples: PREVIEW_SAMPLES };
  }

  function look(req) { // the render options every request carries (a preview keeps its own quarter size)
    if (!textured.checked) req.textured = false;
    if (size.value && req.label !== 'preview') req.size = size.value;
    return req;
  }

  previewButton.addEventListener('click', () => submit(look(previewRequest())));
  renderButton.addEventListener('click', () => submit(look(uploaded ? { camera_path: uploaded } : { preset: spec() })));

  let scene_w = 0, scene_h = 0;
  (async () => {
    try {
      const t = await get(`/v1/scenes/${scene.id}/cameras`);
      scene_w = t.w ?? t.frames[0].w;
      scene_h = t.h ?? t.frames[0].h;
      if (sizes && sizes.source.join() !== sizes.working.join()) { // prepare kept the clip's larger frames
        const cost = (sizes.source[0] * sizes.source[1]) / (sizes.working[0] * sizes.working[1]);
        sizeHint.textContent = `The clip's own size is sharper and takes about ${cost.toFixed(1)}× the render time ` +
          'of the working size: the time grows with the pixels.';
      }
      showEstimate();
      const cams = capturedCameras(t);
      const swept = sweptDegrees(cams);
      span.dataset.degrees = swept.toFixed(1);
      span.textContent = `Your clip's cameras turn ${Math.round(swept)}° around the scene: the frozen moment and ` +
        'the renders hold between the grey cameras (the presets keep to them unless swept past); beyond them the ' +
        'scene was never seen and splays into sheets and holes.';
      const points = scene.links.points ? await loadPoints(scene.links.points) : null;
      view?.setCapture(cams, points);
      const n = points?.getAttribute('position')?.count ?? 0;
      counts = `${cams.length} captured cameras, ${n} points`;
      caption.dataset.cameras = cams.length;
      caption.dataset.points = n;
      caption.textContent = counts;
      loadLive();
      if (momentLink) momentSoon(0);
      else momentStatus.textContent = 'The scene frozen in 3D appears here once training has finished.';
      await refreshPath();
    } catch (err) { showError(err); }
  })();

  return {
    setEnabled(on) { previewButton.disabled = renderButton.disabled = !on; },
    // the scene polled again: once training has ended, its frozen moment
    update(s) {
      latest = s;
      showEstimate();
      if (s.links.moment && !momentLink) { momentLink = s.links.moment; if (view?.cams) momentSoon(0); }
      if (s.links.live && !liveLink) { liveLink = s.links.live; if (view?.cams) loadLive(); }
    },
    dispose() { clearTimeout(timer); clearTimeout(momentTimer); momentSeq++; view?.dispose(); },
  };
}
