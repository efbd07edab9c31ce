// #/scenes/<id>: live status (stage, progress, ETA, preview, prepare report, errors in plain words), the shot
// designer once the cameras are known, and the scene's renders.
import { get, poll, request } from './api.js';
import { badge, errorBox, h, progressBlock, replace, when } from './dom.js';
import { shotDesigner } from './designer.js';
import { rendersPanel } from './renders.js';

const ACTIVE = ['queued', 'preparing', 'training'];

const POINTS_PRIORS = ['sfm-points', 'triangulated-flow']; // nsff_core's names of the classical prior

function depthPrior(p) {
  if (!p.depth_prior) return '';
  const took = p.depth_prior_s !== undefined && p.depth_prior_s !== null ? ` (${p.depth_prior_s.toFixed(1)} s)` : '';
  if (!POINTS_PRIORS.includes(p.depth_prior)) return `the depth model ${p.depth_prior}${took}`;
  return `the scene's 3D points only${took}: no depth model is installed on this server (what that costs, and ` +
    'how to add one, is in the warnings below)';
}

function subjectFound(s) {
  if (!s) return '';
  if (s.seed === 'none') return `not found (${s.why_none}): the moving pixels stand for it; to mark it, upload ` +
    'the clip again with a subject box (subject_box=TIME,X0,Y0,X1,Y1)';
  const how = s.seed === 'box' ? 'from your box' : 'where the cameras aim';
  const by = s.box_by === 'motion' ? ' by what moves in it (GrabCut could not part it from the background)' : '';
  return `found ${how} (frame ${s.seed_frame})${by}, ${(100 * s.subject_fraction).toFixed(1)}% of the pixels: ` +
    'check it in the frames below';
}

function subjectSheet(links) {
  if (!links?.subject) return null;
  return h('figure', { class: 'subject-sheet' },
    h('img', { src: links.subject, id: 'subject-sheet', alt: 'six frames of the clip with what was taken as the ' +
      'subject tinted magenta' }),
    h('figcaption', {}, 'What was taken as the subject (tinted): the shot draws it from these frames'));
}

function prepareReport(p, state, links) {
  if (!p && state === 'failed') return h('p', {}, 'None: the clip could not be prepared (the reason is above).');
  if (!p && state === 'canceled') return h('p', {}, 'None: the scene was canceled before its clip was prepared.');
  if (!p) return h('p', {}, 'Known once the clip is prepared.');
  const rows = [
    ['Frames used', p.stride > 1 ? `${p.frames} of the clip's ${p.clip_frames} (one in ${p.stride}: about 30 train ` +
      'best; set max_frames or fps on upload to choose others)' : `${p.frames}`],
    ['Frames registered', `${p.registered} of ${p.frames}`],
    ['Camera poses', p.pose_source === 'colmap' ? 'COLMAP (structure from motion)' : p.pose_source],
    ['3D points', p.points ?? ''],
    ['Optical flow', p.flow ?? ''],
    ['Depth prior', depthPrior(p)],
    ['Moving pixels (motion masks)', p.masked_fraction === undefined ? '' : `${(100 * p.masked_fraction).toFixed(1)}%`],
    ['The subject', subjectFound(p.subject)],
  ];
  return h('div', {},
    h('dl', { class: 'report' }, rows.map(([k, v]) => [h('dt', {}, k), h('dd', {}, String(v))])),
    subjectSheet(links),
    p.warnings?.length ? h('ul', { class: 'warnings', 'aria-label': 'prepare warnings' },
      p.warnings.map((w) => h('li', {}, w))) : null);
}

function trainReport(t) {
  if (!t) return null;
  const parts = [];
  if (t.preset) parts.push(`preset ${t.preset}`);
  if (t.steps !== undefined) parts.push(`${t.steps} steps`);
  if (t.psnr !== undefined && t.psnr !== null) parts.push(`training PSNR ${Number(t.psnr).toFixed(2)} dB`);
  return parts.length ? h('p', { class: 'train-report' }, `Training: ${parts.join(' · ')}`) : null;
}

function figures(q) {
  const parts = [`PSNR ${q.psnr.toFixed(2)} dB`];
  if (q.psnr_moving !== null && q.psnr_moving !== undefined) parts.push(`the subject (moving pixels) ${q.psnr_moving.toFixed(2)} dB`);
  parts.push(`SSIM ${q.ssim.toFixed(3)}`);
  if (typeof q.lpips === 'number') parts.push(`LPIPS ${q.lpips.toFixed(3)}`);
  return parts.join(' · ');
}

function qualityReport(q) {
  if (!q) return null;
  const frames = q.names.length === 1 ? 'frame' : 'frames';
  const field = q.textured && q.field_only ? ` (the trained fields' own colours: ${figures(q.field_only)})` : '';
  const s = q.subject_sweep;
  const sweep = s ? `. The subject along a frozen sweep: drawn whole in ${Math.round(100 * s.coverage)}% of ` +
    `${s.views} views, opacity ${s.opacity.toFixed(2)}${s.warning ? ` (warning: ${s.warning})` : ''}` : '';
  return h('p', { class: 'quality', id: 'quality' },
    `Quality on ${q.names.length} ${frames} of your clip left out of training` +
    `${q.textured ? ', textured from the other frames as your renders are' : ''}: ${figures(q)}${field}${sweep}`);
}

// The step running, in the worker's words (prepare's optical flow, training, textures, frozen moments, scoring)
function sceneStep(scene) {
  if (scene.state === 'ready') return 'ready';
  return scene.progress?.step || scene.stage || '';
}

export function sceneView(main, sceneId, authLost) {
  const title = h('h1', {}, 'Scene');
  const state = h('span');
  const actions = h('div', { class: 'actions' });
  const status = h('div', { id: 'scene-status' });
  const previewImg = h('img', { alt: 'the latest training preview: a rendered training view', id: 'preview' });
  const previewCaption = h('figcaption', {}, 'Latest training preview');
  const preview = h('figure', { class: 'preview', hidden: true }, previewImg, previewCaption);
  previewImg.addEventListener('load', () => { // shown as rendered, never enlarged: a blur there is the training's
    previewCaption.textContent = `Latest training preview: ${previewImg.naturalWidth}×${previewImg.naturalHeight} px, ` +
      'a training view rendered by the fields as they are now';
  });
  const report = h('div', { id: 'prepare-report' });
  const designerSlot = h('section', { class: 'card', 'aria-labelledby': 'designer-title' },
    h('h2', { id: 'designer-title' }, 'Shot designer'),
    h('p', { class: 'muted', id: 'designer-wait' }, 'The shot designer opens once the cameras are known (after prepare).'));
  const renders = rendersPanel(sceneId, authLost);
  const banner = h('p', { class: 'alert', role: 'alert', hidden: true });

  replace(main,
    h('p', {}, h('a', { href: '#/' }, '← All scenes')),
    h('div', { class: 'title-row' }, title, state, actions), banner,
    h('div', { class: 'two' },
      h('section', { class: 'card', 'aria-labelledby': 'status-title' },
        h('h2', { id: 'status-title' }, 'Status'), status, preview),
      h('section', { class: 'card', 'aria-labelledby': 'report-title' },
        h('h2', { id: 'report-title' }, 'Prepare report'), report)),
    designerSlot, renders.element);

  let designer = null;
  let shown = '';
  let previewAt = null;
  const stop = poll(async () => {
    const scene = await get(`/v1/scenes/${sceneId}`);
    banner.hidden = true;
    const now = JSON.stringify(scene);
    if (now !== shown) {
      shown = now;
      title.textContent = scene.name || scene.id;
      replace(state, badge(scene.state));
      replace(actions,
        ACTIVE.includes(scene.state) ? h('button', { type: 'button', onclick: () => act('cancel') }, 'Cancel') : null,
        h('button', { type: 'button', class: 'danger', onclick: () => act('delete') }, 'Delete'));
      replace(status,
        h('p', { id: 'scene-step' }, `Stage: ${sceneStep(scene)} · created ${when(scene.created_at)}`),
        progressBlock(scene, 'Scene progress'), errorBox(scene), trainReport(scene.train), qualityReport(scene.quality));
      replace(report, prepareReport(scene.prepare, scene.state, scene.links));
      if (scene.links.preview && scene.progress?.updated_at !== previewAt) {
        previewAt = scene.progress?.updated_at;
        previewImg.src = `${scene.links.preview}?t=${previewAt}`; // the media cookie authorises it
        preview.hidden = false;
      }
    }
    if (scene.links.cameras && !designer) {
      designerSlot.querySelector('#designer-wait')?.remove();
      designer = shotDesigner(designerSlot, scene, (req) => renders.submit(req));
    }
    const usable = !['failed', 'canceled'].includes(scene.state);
    designer?.setEnabled(usable);
    designer?.update(scene);
    renders.setUsable(usable);
    const wait = designerSlot.querySelector('#designer-wait');
    if (wait && !usable) wait.textContent = `This scene is ${scene.state}: no shot can be rendered from it.`;
    await renders.refresh();
  }, 1500, (err) => {
    if (err.status === 401) return authLost(err);
    if (err.status === 404) { stop(); return replace(main, h('p', { class: 'alert', role: 'alert' }, err.message),
      h('p', {}, h('a', { href: '#/' }, 'Back to your scenes'))); }
    banner.textContent = err.message;
    banner.hidden = false;
  });

  async function act(what) {
    if (what === 'delete' && !confirm('Delete this scene, its renders and all their files? This cannot be undone.')) return;
    try {
      if (what === 'cancel') await request('POST', `/v1/scenes/${sceneId}/cancel`);
      else { await request('DELETE', `/v1/scenes/${sceneId}`); location.hash = '#/'; }
    } catch (err) {
      banner.textContent = err.message;
      banner.hidden = false;
    }
  }

  return () => { stop(); designer?.dispose(); };
}
