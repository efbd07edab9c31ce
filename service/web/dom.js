// DOM building without innerHTML (scene names and server messages are text, never markup), and formatting.

export function h(tag, props = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(props || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith('on')) el.addEventListener(k.slice(2), v);
    else if (k === 'class') el.className = v;
    else if (k in el && typeof v !== 'string') el[k] = v;
    else el.setAttribute(k, v === true ? '' : v);
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const c of children.flat(Infinity)) {
    if (c === undefined || c === null || c === false) continue;
    el.append(c instanceof Node ? c : String(c));
  }
}

export function replace(el, ...children) {
  el.replaceChildren();
  append(el, children);
  return el;
}

export function duration(s) {
  if (s === null || s === undefined || !isFinite(s)) return '';
  s = Math.max(0, Math.round(s));
  if (s < 60) return `${s} s`;
  const m = Math.floor(s / 60);
  return m < 60 ? `${m} min ${s % 60} s` : `${Math.floor(m / 60)} h ${m % 60} min`;
}

export function when(t) {
  return t ? new Date(t * 1000).toLocaleString() : '';
}

// binary units, as the README and the server's settings state sizes (a 50 GiB quota, a 2 GiB upload)
export function bytes(n) {
  if (!n && n !== 0) return '';
  const u = ['B', 'KiB', 'MiB', 'GiB', 'TiB'];
  let i = 0;
  while (n >= 1024 && i < u.length - 1) { n /= 1024; i++; }
  return `${n.toFixed(i ? 1 : 0)} ${u[i]}`;
}

export function badge(state) {
  return h('span', { class: `badge state-${state}` }, state);
}

const STAGE_WORDS = { prepare: 'Preparing the clip', train: 'Training', render: 'Rendering' };

// A failed or canceled job in plain words: what failed, why (the server's message), what to do.
export function errorBox(resource) {
  const err = resource.error;
  if (!err) return null;
  if (resource.state === 'canceled') {
    return h('div', { class: 'notice', role: 'status' }, h('strong', {}, 'Canceled. '), err.message || '');
  }
  const what = STAGE_WORDS[resource.stage] || 'The job';
  const next = resource.id.startsWith('scn_')
    ? 'Fix the clip (or its options) and upload it again as a new scene.'
    : 'Adjust the shot and render again.';
  return h('div', { class: 'alert', role: 'alert' },
    h('strong', {}, `${what} failed. `), err.message || err.code, h('br'), next);
}

// A job's progress bar. `whole`: the bar's name when it spans all the resource's stages (a scene's, from upload
// to ready: it never goes backwards); otherwise it is named after the stage running.
export function progressBlock(resource, whole = null) {
  if (['failed', 'canceled'].includes(resource.state)) return null; // the error box says what happened
  const p = resource.progress || {};
  const active = resource.state !== 'ready';
  const pct = Math.round(100 * (p.fraction || 0));
  const label = whole || `${STAGE_WORDS[resource.stage] || resource.stage || ''} progress`;
  return h('div', { class: 'progress-block' },
    h('progress', { max: 100, value: resource.state === 'ready' ? 100 : pct, 'aria-label': label }),
    h('p', { class: 'progress-text', 'aria-live': 'polite' },
      `${pct}%`, p.message ? ` · ${p.message}` : '',
      active && p.eta_s ? ` · about ${duration(p.eta_s)} left` : ''),
    resource.last_attempt_error ? h('p', { class: 'notice' }, `Retrying: ${resource.last_attempt_error}`) : null);
}

export function field(label, input, hint) {
  const id = input.id || `f-${Math.random().toString(36).slice(2)}`;
  input.id = id;
  return h('div', { class: 'field' }, h('label', { for: id }, label), input, hint ? h('small', {}, hint) : null);
}
