// A scene's renders: queued/rendering progress, then the mp4 in a player (seeking uses Range requests),
// a frame strip and the downloads.
import { get, post, request } from './api.js';
import { badge, bytes, errorBox, h, progressBlock, replace, when } from './dom.js';

const STRIP = 10; // thumbnails in a frame strip

function describe(r) {
  const samples = r.samples ? ` · ${r.samples} samples a ray` : '';
  const size = r.size === 'source' ? " · the clip's own size" : '';
  const look = r.textured === false || r.result?.textured === false ? " · the fields' colours only" : '';
  return shot(r) + samples + size + look;
}

function shot(r) {
  const p = r.preset;
  if (!p) return `custom camera path · ${r.frames} frames`;
  const t = p.name === 'slowmo' ? `time ${p.time} → ${p.time_end ?? Math.min(1, p.time + 0.25)}` :
    p.name === 'replay' ? 'captured times' : `frozen at ${p.time}`;
  return `${p.name} · ${p.name === 'replay' ? 'captured cameras' : `${p.frames} frames`} · ${p.fps} fps · ${t}`;
}

function player(r) {
  const res = r.result;
  const video = h('video', { controls: true, muted: true, playsinline: true, preload: 'metadata', loop: true,
    src: r.links.video, width: res.width, height: res.height, poster: r.links.frame.replace('{index}', 0),
    'aria-label': `render ${r.label || r.id}` });
  // a small render is not stretched past 4x its size, nor below the width its controls need; a tall one is
  // never taller than 70% of the window (a portrait shot fits a laptop's screen whole)
  video.style.maxWidth = `min(${Math.min(768, Math.max(4 * res.width, 240))}px, calc(70vh * ${res.width / res.height}))`;
  const picks = Array.from({ length: Math.min(STRIP, res.frames) },
    (_, k) => Math.round(k * (res.frames - 1) / Math.max(1, Math.min(STRIP, res.frames) - 1)));
  const strip = h('ol', { class: 'strip', 'aria-label': 'frames' }, [...new Set(picks)].map((i) =>
    h('li', {}, h('button', { type: 'button', title: `go to frame ${i}`, 'aria-label': `go to frame ${i}`,
      onclick: () => { video.currentTime = (i + 0.5) / res.fps; video.pause(); } },
      h('img', { src: r.links.frame.replace('{index}', i), alt: '', loading: 'lazy', width: 96 })))));
  const downloads = h('p', { class: 'downloads' },
    h('a', { href: r.links.video, download: `${r.id}.mp4` }, `Download mp4 (${bytes(res.video_bytes)})`), ' · ',
    h('a', { href: r.links.frames_zip, download: `${r.id}-frames.zip` }, 'Download frames (zip of PNG)'),
    ` · ${res.frames} frames (${(res.frames / res.fps).toFixed(res.frames / res.fps < 10 ? 2 : 1)} s), ` +
    `${res.width}×${res.height}, ${res.fps} fps` +
    (r.label === 'preview' ? ' (a quick preview: smaller, fewer frames and samples)' : ''));
  return [video, strip, downloads];
}

export function rendersPanel(sceneId, authLost) {
  const list = h('div', { class: 'renders' });
  const alert = h('p', { class: 'alert', role: 'alert', id: 'render-error', hidden: true });
  const element = h('section', { class: 'card', 'aria-labelledby': 'renders-title' },
    h('h2', { id: 'renders-title' }, 'Renders'), alert, list);
  const cards = new Map(); // id -> {el, shown}
  let usable = true; // false once the scene failed or was canceled: no shot can be designed

  function card(r) {
    const active = ['queued', 'rendering'].includes(r.state);
    return h('article', { class: 'render', 'data-render': r.id, 'data-state': r.state, 'aria-label': r.label || r.id },
      h('header', {}, h('h3', {}, r.label === 'preview' ? 'Quick preview' : r.label || 'Render'), badge(r.state),
        h('small', {}, ` ${r.id} · ${when(r.created_at)}`)),
      h('p', {}, describe(r)),
      r.state === 'ready' ? player(r) : null,
      active ? progressBlock(r) : null,
      errorBox(r),
      h('div', { class: 'actions' },
        active ? h('button', { type: 'button', onclick: () => act(r, 'cancel') }, 'Cancel') : null,
        h('button', { type: 'button', class: 'danger', onclick: () => act(r, 'delete') }, 'Delete')));
  }

  async function act(r, what) {
    try {
      if (what === 'cancel') await request('POST', `/v1/renders/${r.id}/cancel`);
      else await request('DELETE', `/v1/renders/${r.id}`);
      await refresh();
    } catch (err) { show(err); }
  }

  function show(err) {
    if (err.status === 401) return authLost(err);
    alert.textContent = err.message;
    alert.hidden = false;
  }

  async function refresh() {
    const page = await get(`/v1/scenes/${sceneId}/renders`, { limit: 50 });
    const ids = new Set(page.items.map((r) => r.id));
    for (const id of cards.keys()) if (!ids.has(id)) { cards.get(id).el.remove(); cards.delete(id); }
    let prev = null;
    for (const r of page.items) {
      const shown = JSON.stringify([r.state, r.progress, r.error, r.last_attempt_error]);
      let c = cards.get(r.id);
      if (!c || c.shown !== shown) { // rebuilt only on change, so a playing video is left alone
        const el = card(r);
        if (c) c.el.replaceWith(el);
        c = { el, shown };
        cards.set(r.id, c);
      }
      if (prev ? prev.nextSibling !== c.el : list.firstChild !== c.el) {
        if (prev) prev.after(c.el); else list.prepend(c.el);
      }
      prev = c.el;
    }
    if (!page.items.length) replace(list, h('p', { class: 'muted' }, usable ? 'No renders yet: design a shot above.' : 'No renders.'));
    else list.querySelector(':scope > p.muted')?.remove();
  }

  async function submit(req) {
    alert.hidden = true;
    try {
      const r = await post(`/v1/scenes/${sceneId}/renders`, req);
      await refresh();
      return r;
    } catch (err) { show(err); return null; }
  }

  function setUsable(v) { usable = v; }

  return { element, refresh, submit, setUsable };
}
