// The /v1 API from the browser: the key lives in localStorage and goes in the X-API-Key header; media and
// downloads (<video>, <img>, links) use the read-only cookie that POST /v1/session sets.

const KEY = 'bullettime.apiKey';

export class ApiError extends Error {
  constructor(status, code, message, field) {
    super(message);
    this.status = status;
    this.code = code;
    this.field = field;
  }
}

export const key = {
  get: () => localStorage.getItem(KEY),
  set: (k) => localStorage.setItem(KEY, k),
  clear: () => localStorage.removeItem(KEY),
};

function url(path, query) {
  const u = new URL(path, location.origin);
  for (const [k, v] of Object.entries(query || {})) {
    if (v === undefined || v === null || v === '') continue;
    for (const one of Array.isArray(v) ? v : [v]) u.searchParams.append(k, one);
  }
  return u.pathname + u.search;
}

async function failure(status, text) {
  let err = {};
  try { err = JSON.parse(text).error || {}; } catch { /* not our JSON: a proxy's page */ }
  return new ApiError(status, err.code || 'http_error',
    err.message || `the server answered ${status}; try again in a moment`, err.field);
}

// fetch with the key; a network failure or an error answer becomes an ApiError.
async function send(method, path, { body, query, apiKey } = {}) {
  const headers = { 'X-API-Key': apiKey || key.get() || '' };
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  let res;
  try {
    res = await fetch(url(path, query), { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  } catch (e) {
    throw new ApiError(0, 'network', 'the server cannot be reached; check your connection and retry');
  }
  if (!res.ok) throw await failure(res.status, await res.text());
  return res;
}

export async function request(method, path, options = {}) {
  const res = await send(method, path, options);
  const text = res.status === 204 ? '' : await res.text();
  return text ? JSON.parse(text) : null;
}

export const get = (path, query) => request('GET', path, { query });

// A binary file (e.g. the scene's points.ply) as an ArrayBuffer.
export async function getBytes(path) {
  return (await send('GET', path)).arrayBuffer();
}

// The Response itself, for a binary answer whose headers say something (e.g. the moment's X-Moment-Time).
export const getResponse = (path, query) => send('GET', path, { query });
export const post = (path, body, query) => request('POST', path, { body, query });

// Sign in: the server checks the key and sets the media cookie; the key is kept only if it is good.
export async function signIn(apiKey) {
  const who = await request('POST', '/v1/session', { apiKey });
  key.set(apiKey);
  return who;
}

export async function signOut() {
  try { await request('DELETE', '/v1/session'); } finally { key.clear(); }
}

// The clip is the request body itself (no multipart); XMLHttpRequest, because fetch reports no upload progress.
export function upload(file, query, onProgress) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open('POST', url('/v1/scenes', query));
    xhr.setRequestHeader('X-API-Key', key.get() || '');
    xhr.setRequestHeader('Content-Type', file.type || 'application/octet-stream');
    xhr.upload.onprogress = (e) => { if (e.lengthComputable) onProgress(e.loaded / e.total); };
    xhr.onload = async () => {
      if (xhr.status >= 200 && xhr.status < 300) resolve(JSON.parse(xhr.responseText));
      else reject(await failure(xhr.status, xhr.responseText));
    };
    xhr.onerror = () => reject(new ApiError(0, 'network', 'the upload was interrupted; check your connection and retry'));
    xhr.send(file);
  });
}

// Call fn now and every `ms` until stop() (what a view returns on leaving); errors go to onError.
export function poll(fn, ms, onError) {
  let timer = null;
  let stopped = false;
  const tick = async () => {
    try { await fn(); } catch (e) { onError?.(e); }
    if (!stopped) timer = setTimeout(tick, ms);
  };
  tick();
  return () => { stopped = true; clearTimeout(timer); };
}
