// The studio's box around its subject, drawn on a frame of the chosen clip before it is uploaded: the clip plays
// from the disk in a <video>, a slider picks the moment, a drag on the frame draws the box. Its value is the API's
// subject_box, "TIME,X0,Y0,X1,Y1": seconds into the clip, then the corners as fractions of the frame.
import { h } from './dom.js';

const VIDEO = /\.(mp4|mov|m4v|mkv|webm|avi)$/i; // the upload's video types, for a file the browser gives no type
const MIN_SIDE = 0.02; // a box narrower than this share of the frame is a click, not a box
const STAGE = [640, 360]; // the largest the frame is shown, px

export function subjectPicker() {
  const video = h('video', { muted: true, playsinline: true, preload: 'auto', id: 'subject-video',
    'aria-label': 'a frame of your clip' });
  const overlay = h('canvas', { class: 'box-overlay', id: 'subject-canvas', role: 'img',
    'aria-label': 'drag over the frame to box the subject' });
  const time = h('input', { type: 'range', id: 'subject-time', min: 0, max: 0, step: 0.01, value: 0,
    'aria-label': 'the moment of the clip to box the subject in' });
  const readout = h('output', { for: 'subject-time', id: 'subject-readout' }, '');
  const clear = h('button', { type: 'button', id: 'subject-clear', disabled: true }, 'Clear the box');
  const element = h('fieldset', { class: 'subject-picker', id: 'subject-picker', hidden: true },
    h('legend', {}, 'The subject (optional)'),
    h('p', { class: 'hint' }, 'Drag a box around the moving subject on any frame: it is followed through the ' +
      'clip and drawn from its own frames in every shot. Without a box it is looked for where the cameras aim.'),
    h('div', { class: 'box-stage' }, video, overlay),
    h('div', { class: 'slider' }, time, readout), h('div', { class: 'actions' }, clear));

  let box = null; // [x0, y0, x1, y1] fractions, at `at` seconds
  let at = 0;
  let drag = null;
  let url = null;

  function say() {
    element.dataset.box = value();
    readout.textContent = box ? `Box at ${at.toFixed(2)} s: ${box.map((v) => v.toFixed(2)).join(', ')}`
      : `${Number(time.value).toFixed(2)} s: drag on the frame to box the subject`;
    clear.disabled = !box;
  }

  function draw(rect = box) {
    const w = overlay.clientWidth, ht = overlay.clientHeight;
    overlay.width = w;
    overlay.height = ht;
    const g = overlay.getContext('2d');
    g.clearRect(0, 0, w, ht);
    if (!rect) return;
    const [x0, y0, x1, y1] = rect;
    g.strokeStyle = '#ff40c8';
    g.lineWidth = 2;
    g.strokeRect(x0 * w, y0 * ht, (x1 - x0) * w, (y1 - y0) * ht);
  }

  const fraction = (e) => {
    const r = overlay.getBoundingClientRect();
    return [Math.min(1, Math.max(0, (e.clientX - r.left) / r.width)), Math.min(1, Math.max(0, (e.clientY - r.top) / r.height))];
  };
  overlay.addEventListener('pointerdown', (e) => {
    if (video.seeking || video.readyState < 2) return; // the frame shown must be the one the box is for
    drag = fraction(e);
    overlay.setPointerCapture(e.pointerId);
  });
  overlay.addEventListener('pointermove', (e) => {
    if (!drag) return;
    const [x, y] = fraction(e);
    draw([Math.min(drag[0], x), Math.min(drag[1], y), Math.max(drag[0], x), Math.max(drag[1], y)]);
  });
  overlay.addEventListener('pointerup', (e) => {
    if (!drag) return;
    const [x, y] = fraction(e);
    const rect = [Math.min(drag[0], x), Math.min(drag[1], y), Math.max(drag[0], x), Math.max(drag[1], y)];
    drag = null;
    if (rect[2] - rect[0] >= MIN_SIDE && rect[3] - rect[1] >= MIN_SIDE) { box = rect; at = video.currentTime; }
    draw();
    say();
  });
  overlay.addEventListener('pointercancel', () => { drag = null; draw(); });
  // the box belongs to its frame: moving to another moment clears it
  time.addEventListener('input', () => { video.currentTime = Number(time.value); box = null; draw(); say(); });
  clear.addEventListener('click', () => { box = null; draw(); say(); });
  // the frame shown whole at up to STAGE px, its box the picture's own (the overlay's fractions are the frame's)
  function fit() {
    const vw = video.videoWidth, vh = video.videoHeight;
    if (!vw || !vh) return;
    const room = element.clientWidth ? element.clientWidth - 32 : STAGE[0];
    const k = Math.min(STAGE[0] / vw, STAGE[1] / vh, room / vw);
    video.style.width = `${Math.round(vw * k)}px`;
    video.style.height = `${Math.round(vh * k)}px`;
    draw();
  }
  video.addEventListener('loadedmetadata', () => {
    fit();
    time.max = Math.max(0, video.duration - 0.01).toFixed(2);
    element.dataset.duration = video.duration;
    say();
  });
  video.addEventListener('seeked', () => { element.dataset.shown = video.currentTime; });
  video.addEventListener('error', () => { // a codec this browser lacks: the server decodes it all the same
    readout.textContent = 'This browser cannot show this clip\'s frames: upload it without a box (the subject is ' +
      'then looked for where the cameras aim), or give subject_box=TIME,X0,Y0,X1,Y1 to the API.';
  });
  new ResizeObserver(() => fit()).observe(element);

  function value() {
    return box ? [at, ...box].map((v) => Number(v.toFixed(3))).join(',') : '';
  }

  return {
    element,
    value,
    // a new file chosen: a video shows its first frame to box; anything else (a zip of frames) hides the picker
    choose(file) {
      if (url) URL.revokeObjectURL(url);
      url = null;
      box = null;
      draw();
      element.hidden = !file || !(file.type.startsWith('video/') || VIDEO.test(file.name));
      if (element.hidden) { video.removeAttribute('src'); return; }
      url = URL.createObjectURL(file);
      video.src = url;
      time.value = 0;
      say();
    },
  };
}
