// #/ : upload a clip (with a real progress bar) and the tenant's scenes with their states.
import { get, poll, upload } from './api.js';
import { badge, bytes, field, h, replace, when } from './dom.js';
import { subjectPicker } from './subject_box.js';

// the upload's options (presets, ranges, defaults) are the API's own, read from its OpenAPI document rather
// than copied here
async function uploadParameters() {
  const spec = await (await fetch('/openapi.json')).json();
  // an optional parameter's schema is anyOf [the value's, null]; the default sits beside it
  const value = (s) => ({ ...((s.anyOf || [s]).find((x) => x.type !== 'null') || s), default: s.default });
  return Object.fromEntries(spec.paths['/v1/scenes'].post.parameters.map((p) => [p.name, value(p.schema)]));
}

function constrain(input, schema) {
  if (!schema) return;
  if (schema.minimum !== undefined) input.min = schema.minimum;
  if (schema.maximum !== undefined) input.max = schema.maximum;
  if (schema.default !== undefined && schema.default !== null) input.placeholder = String(schema.default);
}

function number(name, props = {}) {
  return h('input', { type: 'number', name, inputmode: 'decimal', ...props });
}

function uploadCard() {
  const file = h('input', { type: 'file', name: 'clip', required: true,
    accept: 'video/*,.mp4,.mov,.mkv,.webm,.avi,.zip,application/zip' });
  const name = h('input', { type: 'text', name: 'name', maxlength: 200, placeholder: 'the clip\'s file name' });
  const options = {
    max_frames: number('max_frames', { step: 1, placeholder: 'about 30' }),
    height: number('height', { step: 1 }),
    fps: number('fps', { step: 'any', placeholder: 'the clip\'s' }),
    start: number('start', { step: 'any', placeholder: '0' }),
    end: number('end', { step: 'any', placeholder: 'the end' }),
    train_minutes: number('train_minutes', { step: 'any', placeholder: 'server default' }),
    preset: h('select', { name: 'preset' }, h('option', { value: '' }, 'server default')),
  };
  uploadParameters().then((schema) => {
    for (const [k, input] of Object.entries(options)) if (input.type === 'number') constrain(input, schema[k]);
    options.preset.append(...(schema.preset?.enum || []).map((p) => h('option', { value: p }, p)));
  }, () => {}); // without the document the server still checks every option; only its default preset is offered
  const picker = subjectPicker();
  file.addEventListener('change', () => picker.choose(file.files[0]));
  const bar = h('progress', { max: 100, value: 0, 'aria-label': 'upload progress', hidden: true });
  const status = h('p', { class: 'progress-text', 'aria-live': 'polite' });
  const alert = h('p', { class: 'alert', role: 'alert', id: 'upload-error', hidden: true });
  const button = h('button', { type: 'submit' }, 'Upload');
  const form = h('form', { class: 'card', 'aria-labelledby': 'upload-title' },
    h('h2', { id: 'upload-title' }, 'New scene'),
    h('p', {}, 'A clip filmed by one camera moving around a moving subject (mp4, mov, mkv, webm, avi), or a zip of ' +
      'frames with transforms.json or poses_bounds.npy.'),
    h('p', { class: 'hint', id: 'depth-prior-hint' }, 'The moving subject\'s depth comes from the depth model ' +
      'installed on this server\'s workers, where there is one; the scene\'s page says which depth prior was used.'),
    h('div', { class: 'row' }, field('Clip', file), field('Name', name)),
    picker.element,
    h('details', {}, h('summary', {}, 'Options'),
      h('div', { class: 'grid' },
        field('Max frames', options.max_frames),
        field('Working height (px)', options.height, '0 keeps the source size'),
        field('Frame rate', options.fps), field('Start (s)', options.start), field('End (s)', options.end),
        field('Training preset', options.preset), field('Training minutes', options.train_minutes))),
    h('div', { class: 'actions' }, button), bar, status, alert);

  form.addEventListener('submit', async (e) => {
    e.preventDefault();
    const f = file.files[0];
    if (!f) return;
    // an unnamed scene is titled by its clip's file name (without the extension), not by its raw id
    const query = { name: name.value.trim() || f.name.replace(/\.[^.]*$/, '').trim().slice(0, name.maxLength) };
    for (const [k, input] of Object.entries(options)) query[k] = input.value.trim();
    if (picker.value()) query.subject_box = picker.value();
    button.disabled = true;
    alert.hidden = true;
    bar.hidden = false;
    bar.value = 0;
    status.textContent = `Uploading ${f.name} (${bytes(f.size)})…`;
    try {
      const scene = await upload(f, query, (frac) => {
        bar.value = Math.round(100 * frac);
        status.textContent = `Uploading ${f.name}: ${Math.round(100 * frac)}% of ${bytes(f.size)}`;
      });
      status.textContent = 'Uploaded.';
      location.hash = `#/scenes/${scene.id}`;
    } catch (err) {
      bar.hidden = true;
      status.textContent = '';
      alert.textContent = `The upload was refused: ${err.message}`;
      alert.hidden = false;
    } finally {
      button.disabled = false;
    }
  });
  return form;
}

function sceneRow(s) {
  const p = s.progress || {};
  const open = h('a', { href: `#/scenes/${s.id}` }, s.name || s.id);
  return h('tr', { 'data-scene': s.id },
    h('td', {}, open),
    h('td', {}, badge(s.state)),
    h('td', {}, s.state === 'failed' ? (s.error?.message || '') :
      ['ready', 'canceled'].includes(s.state) ? '' : `${Math.round(100 * (p.fraction || 0))}% · ${p.message || ''}`),
    h('td', {}, when(s.created_at)));
}

// What the tenant keeps in storage and runs, against its limits (GET /v1/usage): a studio sees the quota
// coming before an upload is refused for it.
function usageLine(u) {
  const store = u.quota_bytes ? `${bytes(u.stored_bytes)} of ${bytes(u.quota_bytes)} stored` +
    (u.stored_bytes >= 0.9 * u.quota_bytes ? ': delete scenes you no longer need (canceled and failed scenes keep ' +
      'their files until you delete them)' : '') : `${bytes(u.stored_bytes)} stored (no quota)`;
  return `${store} · ${u.active_jobs} of ${u.max_active_jobs} jobs queued or running`;
}

export function scenesView(main, authLost) {
  const usage = h('p', { class: 'muted', id: 'usage', 'aria-live': 'polite' });
  const body = h('tbody');
  const list = h('section', { class: 'card', 'aria-labelledby': 'scenes-title' },
    h('h2', { id: 'scenes-title' }, 'Your scenes'), usage,
    h('table', { class: 'scenes' },
      h('thead', {}, h('tr', {}, h('th', { scope: 'col' }, 'Scene'), h('th', { scope: 'col' }, 'State'),
        h('th', { scope: 'col' }, 'Progress'), h('th', { scope: 'col' }, 'Created'))), body));
  const banner = h('p', { class: 'alert', role: 'alert', hidden: true });
  replace(main, h('h1', {}, 'Scenes'), banner, uploadCard(), list);

  let shown = null;
  return poll(async () => {
    const [page, u] = await Promise.all([get('/v1/scenes', { limit: 50 }), get('/v1/usage')]);
    banner.hidden = true;
    usage.textContent = usageLine(u);
    Object.assign(usage.dataset, { stored: u.stored_bytes, active: u.active_jobs });
    const now = JSON.stringify(page.items);
    if (now === shown) return; // rebuilding an unchanged table would steal the keyboard focus
    shown = now;
    if (!page.items.length) {
      replace(body, h('tr', {}, h('td', { colspan: 4 }, 'No scenes yet: upload a clip above.')));
    } else {
      replace(body, page.items.map(sceneRow));
    }
  }, 3000, (err) => {
    if (err.status === 401) return authLost(err);
    banner.textContent = err.message;
    banner.hidden = false;
  });
}
