// The studio page: sign in with an API key, then #/ (upload + scenes) and #/scenes/<id> (status, shot
// designer, renders). Plain ES modules over the /v1 API; three.js is vendored under vendor/.
import { key, signIn, signOut } from './api.js';
import { field, h, replace } from './dom.js';
import { scenesView } from './scenes.js';
import { sceneView } from './scene.js';

const main = document.getElementById('main');
// the tenant, and the key's name when it says more (a tenant's first key is usually named after it)
const signedInAs = (me) => (me.key_name && me.key_name !== me.tenant ? `${me.tenant} (${me.key_name})` : me.tenant);
const who = document.getElementById('who');
const signOutButton = document.getElementById('signout');
let leave = null;

function showSignIn(message) {
  leave?.();
  leave = null;
  who.textContent = '';
  signOutButton.hidden = true;
  const input = h('input', { type: 'password', name: 'key', autocomplete: 'current-password', required: true,
    placeholder: 'bt_…', spellcheck: 'false' });
  const alert = h('p', { class: 'alert', role: 'alert', id: 'signin-error', hidden: !message }, message || '');
  const button = h('button', { type: 'submit' }, 'Sign in');
  const form = h('form', { class: 'card narrow', 'aria-labelledby': 'signin-title' },
    h('h1', { id: 'signin-title' }, 'Sign in'),
    h('p', {}, 'Paste your studio\'s API key. An administrator creates one on the server with ',
      h('code', {}, 'bullettime keys create NAME'), '.'),
    field('API key', input), button, alert);
  form.addEventListener('submit', async (e) => {
    e.preventDefault();
    button.disabled = true;
    alert.hidden = true;
    try {
      const me = await signIn(input.value.trim());
      who.textContent = signedInAs(me);
      route();
    } catch (err) {
      alert.textContent = err.status === 401 ? `That key was not accepted: ${err.message}` : err.message;
      alert.hidden = false;
      input.focus();
    } finally {
      button.disabled = false;
    }
  });
  replace(main, form);
  input.focus();
}

// A view's request came back 401 (key revoked meanwhile): back to sign-in, saying why.
function authLost(err) {
  key.clear();
  showSignIn(`You were signed out: ${err.message}`);
}

function route() {
  leave?.();
  leave = null;
  if (!key.get()) return showSignIn();
  signOutButton.hidden = false;
  const m = location.hash.match(/^#\/scenes\/([\w-]+)$/);
  leave = m ? sceneView(main, m[1], authLost) : scenesView(main, authLost);
}

signOutButton.addEventListener('click', async () => {
  await signOut().catch(() => {});
  location.hash = '#/';
  showSignIn();
});
window.addEventListener('hashchange', route);

async function start() {
  const stored = key.get();
  if (!stored) return showSignIn();
  try {
    const me = await signIn(stored); // renews the media cookie; fails if the key was revoked
    who.textContent = signedInAs(me);
    route();
  } catch (err) {
    if (err.status === 401) authLost(err);
    else replace(main, h('p', { class: 'alert', role: 'alert' }, err.message));
  }
}

start();
