// The live view (issue 49): a scene's shot drawn in WebGL from the run's baked geometry, as the server's
// rasterised render draws it (nsff_core/baked_render.py; the data: nsff_core/live_scene.py, GET
// /v1/scenes/{id}/live.json and live.bin). A view at time t through camera c2w:
//   static   the static meshes of the MESHES frames nearest the view in viewing direction, the nearest drawn first
//            and the others only into its holes (the stencil); each a frame's pixel grid lifted by its depth
//            (each 2x2 block of whole cells as 2 triangles, raster.merged_faces), textured from the frame; then
//            each static pixel's surface point (from
//            the depth buffer) recoloured from the nearest frames that see it with unstructured-lumigraph weights
//            (ViewTexture.colour_static), its mesh's own colour where none does
//   movers   the moving mesh of the frame nearest t, in the same depth buffer
//   holes    filled by pull-push (the render's `pull_push`): a pyramid of weighted means, then each level's holes
//            take the next coarser level's colour
//   subject  the subject layer of the frame nearest t (carried toward its neighbour along its centroid track),
//            shown where its depth is within the occlusion tolerance of the surface's
// Colours pass through as the frames' sRGB bytes, as the render's arithmetic does.
import * as THREE from './vendor/three-0.187.0.min.js';

const MAGIC = 0x42544c31; // b'BTL1'
const MAX_LABELS = 8; // subject ids a frame's layer may carry (shader uniform array)
const PYRAMID_LEVELS = 8; // pull_push's levels

const pad4 = (n) => n + ((4 - (n % 4)) % 4);

// live.bin's blocks, in live.json's order -> [{...the index's frame, w, h, depth Uint16Array (f16 bits),
// static, moving (Uint8Array bits), weight, sharp (Uint8Array), subject: {x0, y0, w, h, depth, alpha, label,
// kept} | null, png Uint8Array}]
export function parseLive(index, buffer) {
  const dv = new DataView(buffer);
  let at = 0;
  return index.frames.map((f) => {
    if (dv.getUint32(at, false) !== MAGIC) throw new Error(`the live view's data is damaged (frame ${f.name})`);
    const w = dv.getUint32(at + 4, true), h = dv.getUint32(at + 8, true), flags = dv.getUint32(at + 12, true);
    const imageBytes = dv.getUint32(at + 16, true);
    at += 20;
    const take = (bytes, Type) => {
      const a = new Type(buffer, at, bytes / Type.BYTES_PER_ELEMENT);
      at += pad4(bytes);
      return a;
    };
    const bits = (ww, hh) => take(Math.ceil((2 * (hh - 1) * (ww - 1)) / 8), Uint8Array);
    const out = { ...f, w, h, depth: take(2 * w * h, Uint16Array), static: bits(w, h), moving: bits(w, h),
      weight: take(w * h, Uint8Array), sharp: take(w * h, Uint8Array), subject: null };
    if (flags & 1) {
      const [x0, y0, sw, sh] = [0, 1, 2, 3].map((k) => dv.getUint32(at + 4 * k, true));
      at += 16;
      out.subject = { x0, y0, w: sw, h: sh, depth: take(2 * sw * sh, Uint16Array), alpha: take(sw * sh, Uint8Array),
        label: take(sw * sh, Uint8Array), kept: bits(sw, sh) };
    }
    out.png = new Uint8Array(buffer, at, imageBytes);
    at += pad4(imageBytes);
    return out;
  });
}

// The triangles of a w x h pixel grid (raster.grid_faces: each 2x2 block a, b / c, d makes (a, b, c), then all
// (b, d, c)) whose bits are set -> vertex indices (16-bit where they fit: less to fetch a vertex). With `merge`
// (a static mesh: raster.merged_faces) each 2x2 block of cells whose 8 triangles are all set is 2 triangles over
// its corners instead.
export function gridIndex(bits, w, h, merge = false) {
  const cells = (h - 1) * (w - 1), bw = merge ? Math.floor((w - 1) / 2) : 0, bh = merge ? Math.floor((h - 1) / 2) : 0;
  const set = (k) => (bits[k >> 3] >> (k & 7)) & 1;
  const whole = new Uint8Array(bw * bh); // the blocks drawn as 2 triangles
  for (let R = 0; R < bh; R++) {
    for (let C = 0; C < bw; C++) {
      let all = 1;
      for (let k = 0; k < 4 && all; k++) {
        const cell = (2 * R + (k >> 1)) * (w - 1) + 2 * C + (k & 1);
        all = set(cell) & set(cells + cell);
      }
      whole[R * bw + C] = all;
    }
  }
  const out = [];
  for (let byte = 0; byte < bits.length; byte++) {
    const v = bits[byte];
    if (!v) continue;
    for (let bit = 0; bit < 8; bit++) {
      if (!(v & (1 << bit))) continue;
      const k = 8 * byte + bit;
      if (k >= 2 * cells) break;
      const cell = k % cells, r = Math.floor(cell / (w - 1)), c = cell % (w - 1), a = r * w + c;
      if ((r >> 1) < bh && (c >> 1) < bw && whole[(r >> 1) * bw + (c >> 1)]) continue;
      if (k < cells) out.push(a, a + 1, a + w); else out.push(a + 1, a + w + 1, a + w);
    }
  }
  for (let R = 0; R < bh; R++) {
    for (let C = 0; C < bw; C++) {
      if (!whole[R * bw + C]) continue;
      const a = 2 * R * w + 2 * C;
      out.push(a, a + 2, a + 2 * w, a + 2, a + 2 * w + 2, a + 2 * w);
    }
  }
  return w * h <= 65536 ? Uint16Array.from(out) : Uint32Array.from(out);
}

// The pixels of a w x h grid that a kept face (bits as gridIndex's) has a corner at -> Uint8Array [w h].
export function keptPixels(bits, w, h) {
  const cells = (h - 1) * (w - 1), at = new Uint8Array(w * h);
  for (let k = 0; k < 2 * cells; k++) {
    if (!((bits[k >> 3] >> (k & 7)) & 1)) continue;
    const cell = k % cells, a = Math.floor(cell / (w - 1)) * w + (cell % (w - 1));
    if (k < cells) { at[a] = 1; at[a + 1] = 1; at[a + w] = 1; } else { at[a + 1] = 1; at[a + w + 1] = 1; at[a + w] = 1; }
  }
  return at;
}

// A mesh's vertices, lifted and coloured once on the CPU (`lifted`): in software WebGL a texture read a vertex
// made the meshes 5x slower. The subject's carry their alpha and label: shifted toward the neighbouring frame.
// A frame's static and moving meshes are textured from the frame (vUv: where the vertex's pixel lies in it), as
// the render's are: a merged block's inside is the frame's own pixels, not its corners' colours blended.
const MESH_VS = `
in vec4 rgba;
in float label;
uniform float depthScale;
uniform vec3 shift[${MAX_LABELS}];
uniform vec2 gridSize;
out vec4 vColour;
out vec2 vUv;
void main() {
  vColour = rgba;
  int w = int(gridSize.x);
  vUv = (vec2(gl_VertexID % w, gl_VertexID / w) + 0.5) / gridSize;
  vec4 view = viewMatrix * vec4(position + shift[int(label) % ${MAX_LABELS}], 1.0);
  // scaled toward the eye: the same pixel, a depth depthScale times its own (the subject's occlusion tolerance)
  gl_Position = projectionMatrix * vec4(view.xyz * depthScale, 1.0);
}`;
const CANDIDATES = 4; // the most frames a static point's colour is looked up in (the index's texture.candidates)
// One candidate source k's view of the fragment's point X (the texturing functions of nsff_core/texturing.py:
// project_into, depth_agreement with the nearest depth, inside_weight, the static weight and sharpness read
// bilinearly, ray_angles + resolution_penalty) -> its colour, how surely it sees X, its penalty and sharpness.
const candidate = (k) => `
  if (${k} < candCount) {
    vec4 pc = candW2c[${k}] * vec4(X, 1.0);
    float z = -pc.z;
    vec2 uv = vec2(candIntr[${k}].x * pc.x / z + candIntr[${k}].z, -candIntr[${k}].y * pc.y / z + candIntr[${k}].w);
    float seen = texelFetch(candDepth${k}, clamp(ivec2(floor(uv)), ivec2(0), ivec2(srcSize) - 1), 0).r;
    float gap = 2.0 * near * (1.0 / z - 1.0 / seen);
    float agree = z > 0.0 && seen > 0.0 ? clamp(1.0 - abs(gap) / tolerance, 0.0, 1.0) : 0.0;
    float inside = clamp(min(min(uv.x, srcSize.x - uv.x), min(uv.y, srcSize.y - uv.y)) / ramp, 0.0, 1.0);
    vec4 aux = texture(candAux${k}, uv / srcSize);
    sees[${k}] = agree * inside * aux.r;
    sharp[${k}] = aux.g;
    cols[${k}] = texture(candImage${k}, uv / srcSize).rgb;
    vec3 a = X - eye, b = X - candCentre[${k}];
    p[${k}] = max(atan(length(cross(a, b)), dot(a, b)) + resWeight * max(0.0, length(b) / max(length(a), 1e-9) - 1.0)
      + hidden * (1.0 - sees[${k}]), 1e-6);
  }`;
// A mesh's fragments: its own colour; alpha 1 on a static mesh, 0.5 on a moving one (so the recolouring pass
// knows which pixels are static), the subject's own alpha on the subject's.
const MESH_FS = `
uniform float flag;
uniform bool isSubject;
uniform sampler2D image;
in vec4 vColour;
in vec2 vUv;
out vec4 colour;
void main() { colour = isSubject ? vColour : vec4(texture(image, vUv).rgb, flag); }`;
// The static pixels recoloured, once each (as the render recolours its z-buffer's static pixels): each pixel's
// surface point X from the depth buffer, looked up in the candidate frames; out: (colour, 1) where a mesh drew,
// (0, 0, 0, 0) in the holes, for pull-push.
const RECOLOUR_FS = `
uniform sampler2D surface;
uniform sampler2D surfaceDepth;
uniform mat4 invProjection;
uniform mat4 viewC2w;
uniform vec2 outSize;
${[0, 1, 2, 3].map((k) => ['candImage', 'candDepth', 'candAux'].map((n) => `uniform sampler2D ${n}${k};`).join('\n'))
    .join('\n')}
uniform mat4 candW2c[${CANDIDATES}];
uniform vec4 candIntr[${CANDIDATES}];
uniform vec3 candCentre[${CANDIDATES}];
uniform int candCount;
uniform int blend;
uniform vec3 eye;
uniform vec2 srcSize;
uniform float tolerance, near, resWeight, hidden, ramp;
out vec4 colour;
void main() {
  ivec2 px = ivec2(gl_FragCoord.xy);
  vec4 own = texelFetch(surface, px, 0);
  if (own.a < 0.75) { colour = own.a > 0.25 ? vec4(own.rgb, 1.0) : vec4(0.0); return; }
  vec4 ndc = vec4(gl_FragCoord.xy / outSize * 2.0 - 1.0, texelFetch(surfaceDepth, px, 0).r * 2.0 - 1.0, 1.0);
  vec4 view = invProjection * ndc;
  vec3 X = (viewC2w * vec4(view.xyz / view.w, 1.0)).xyz;
  float sees[${CANDIDATES}], sharp[${CANDIDATES}], p[${CANDIDATES}];
  vec3 cols[${CANDIDATES}];
  ${[0, 1, 2, 3].map(candidate).join('')}
  // ULR's weights (texturing.ulr_weights): 1 / p, or with more candidates than the blend's k, max(0, 1 - p / p_t)
  // / p for p_t the (k + 1)-th smallest penalty
  float threshold = 0.0;
  if (candCount > blend) {
    float q[${CANDIDATES}];
    for (int i = 0; i < ${CANDIDATES}; i++) q[i] = i < candCount ? p[i] : 1e30;
    for (int i = 0; i < ${CANDIDATES}; i++) for (int j = 0; j < ${CANDIDATES} - 1; j++)
      if (q[j] > q[j + 1]) { float t = q[j]; q[j] = q[j + 1]; q[j + 1] = t; }
    for (int i = 0; i < ${CANDIDATES}; i++) if (i == blend) threshold = q[i];
  }
  vec3 sum = vec3(0.0);
  float total = 0.0, seenWeight = 0.0;
  for (int k = 0; k < ${CANDIDATES}; k++) {
    if (k >= candCount) break;
    float w = (candCount > blend ? max(0.0, 1.0 - p[k] / threshold) / p[k] : 1.0 / p[k]) * sharp[k];
    total += w;
    seenWeight += w * sees[k];
    sum += w * sees[k] * cols[k];
  }
  // blend_sources: the colour of the weight that sees the point, trusted as far as that share goes
  float conf = total > 0.0 ? seenWeight / total : 0.0;
  colour = vec4(conf * sum / max(seenWeight, 1e-12) + (1.0 - conf) * own.rgb, 1.0);
}`;
const QUAD_VS = `void main() { gl_Position = vec4(position.xy, 0.0, 1.0); }`;
const PULL_FS = `
uniform sampler2D src;
uniform ivec2 srcSize;
out vec4 colour;
void main() {
  ivec2 p = 2 * ivec2(gl_FragCoord.xy);
  vec4 s = vec4(0.0);
  float n = 0.0;
  for (int dy = 0; dy < 2; dy++) for (int dx = 0; dx < 2; dx++) {
    ivec2 q = p + ivec2(dx, dy);
    if (q.x < srcSize.x && q.y < srcSize.y) { s += texelFetch(src, q, 0); n += 1.0; }
  }
  colour = s / max(n, 1.0);
}`;
const PUSH_FS = `
uniform sampler2D level;
uniform sampler2D coarse;
uniform vec2 size;
uniform bool coarsest;
out vec4 colour;
void main() {
  vec4 v = texelFetch(level, ivec2(gl_FragCoord.xy), 0);
  vec3 own = v.rgb / max(v.a, 1e-8);
  if (coarsest) { colour = vec4(own, 1.0); return; }
  float known = clamp(v.a, 0.0, 1.0);
  colour = vec4(own * known + texture(coarse, gl_FragCoord.xy / size).rgb * (1.0 - known), 1.0);
}`;
const COMPOSITE_FS = `
uniform sampler2D base;
uniform sampler2D baseDepth;
uniform sampler2D subject;
uniform sampler2D subjectDepth;
out vec4 colour;
void main() {
  ivec2 p = ivec2(gl_FragCoord.xy);
  vec4 s = texelFetch(subject, p, 0);
  float shown = texelFetch(subjectDepth, p, 0).r <= texelFetch(baseDepth, p, 0).r ? s.a : 0.0;
  colour = vec4(shown * s.rgb + (1.0 - shown) * texelFetch(base, p, 0).rgb, 1.0);
}`;
const SHOW_FS = `
uniform sampler2D image;
uniform vec4 box;
out vec4 colour;
void main() { colour = vec4(texture(image, (gl_FragCoord.xy - box.xy) / box.zw).rgb, 1.0); }`;

function shader(fragmentShader, uniforms, vertexShader = QUAD_VS) {
  return new THREE.ShaderMaterial({ glslVersion: THREE.GLSL3, vertexShader, fragmentShader, uniforms,
    depthTest: false, depthWrite: false });
}

function target(w, h, type, { depth = false, linear = false } = {}) {
  const t = new THREE.WebGLRenderTarget(w, h, { type, format: THREE.RGBAFormat, depthBuffer: depth,
    stencilBuffer: depth, minFilter: linear ? THREE.LinearFilter : THREE.NearestFilter,
    magFilter: linear ? THREE.LinearFilter : THREE.NearestFilter, generateMipmaps: false });
  if (depth) {
    t.depthTexture = new THREE.DepthTexture(w, h, THREE.UnsignedInt248Type);
    t.depthTexture.format = THREE.DepthStencilFormat;
  }
  return t;
}

function dataTexture(data, w, h, format, type) {
  const t = new THREE.DataTexture(data, w, h, format, type);
  t.minFilter = t.magFilter = THREE.NearestFilter;
  t.needsUpdate = true;
  return t;
}

// f16 bits -> numbers, by table
const HALF = (() => {
  const t = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const sign = h >> 15 ? -1 : 1, e = (h >> 10) & 31, m = h & 1023;
    if (e === 0) t[h] = sign * m * 2 ** -24; // subnormal
    else if (e === 31) t[h] = m ? NaN : sign * Infinity;
    else t[h] = sign * (1 + m / 1024) * 2 ** (e - 15);
  }
  return t;
})();

// A w x h block of a frame's pixels (its top-left at x0, y0) lifted by their view-axis depths (f16 bits) through
// the frame's camera: world positions [w h 3] (the render's `lift`: pixel centres, OpenGL axes).
export function lifted(depth, w, h, c2w, f, x0 = 0, y0 = 0) {
  const e = c2w.elements, out = new Float32Array(3 * w * h); // column-major
  for (let r = 0, k = 0; r < h; r++) {
    for (let c = 0; c < w; c++, k++) {
      const d = HALF[depth[k]], x = (x0 + c + 0.5 - f.cx) / f.fx * d, y = -(y0 + r + 0.5 - f.cy) / f.fy * d, z = -d;
      out[3 * k] = e[0] * x + e[4] * y + e[8] * z + e[12];
      out[3 * k + 1] = e[1] * x + e[5] * y + e[9] * z + e[13];
      out[3 * k + 2] = e[2] * x + e[6] * y + e[10] * z + e[14];
    }
  }
  return out;
}

const angle = (a, b) => Math.atan2(new THREE.Vector3().crossVectors(a, b).length(), a.dot(b));

export class LiveScene {
  // index: live.json; frames: parseLive's; renderer: the page's THREE.WebGLRenderer
  constructor(index, frames, renderer) {
    this.index = index;
    this.frames = frames;
    this.renderer = renderer;
    this.cams = frames.map((f) => new THREE.Matrix4().set(...f.c2w));
    this.centres = this.cams.map((m) => new THREE.Vector3().setFromMatrixPosition(m));
    const gl = renderer.getContext();
    this.type = gl.getExtension('EXT_color_buffer_float') || gl.getExtension('EXT_color_buffer_half_float')
      ? THREE.HalfFloatType : THREE.UnsignedByteType;
    this.gpu = new Map(); // frame index -> its textures and meshes, made when first drawn
    // "j>k" -> frame k's static mesh cut to what can fill frame j's holes (`holeFill`); sharing the frame's
    // buffers, they go with the renderer
    this.fills = new Map();
    this.drawn = new Map(); // frame j -> the pixels its static mesh keeps a face at
    this.camera = new THREE.PerspectiveCamera();
    this.camera.matrixAutoUpdate = false;
    this.meshScene = new THREE.Scene();
    this.quadScene = new THREE.Scene();
    this.quad = new THREE.Mesh(new THREE.PlaneGeometry(2, 2));
    this.quad.frustumCulled = false;
    this.quadScene.add(this.quad);
    this.quadCamera = new THREE.OrthographicCamera();
    this.targets = null;
    // the recolouring's uniforms, one set shared by every mesh and set for each view (its candidate frames)
    const tex = index.texture;
    this.ulr = { candW2c: { value: Array.from({ length: CANDIDATES }, () => new THREE.Matrix4()) },
      candIntr: { value: Array.from({ length: CANDIDATES }, () => new THREE.Vector4()) },
      candCentre: { value: Array.from({ length: CANDIDATES }, () => new THREE.Vector3()) },
      candCount: { value: 0 }, blend: { value: tex.blend }, eye: { value: new THREE.Vector3() },
      srcSize: { value: new THREE.Vector2(...index.size) }, tolerance: { value: tex.depth_tolerance },
      near: { value: tex.near }, resWeight: { value: tex.resolution_weight }, hidden: { value: tex.hidden_penalty },
      ramp: { value: tex.inside_ramp_px } };
    for (let k = 0; k < CANDIDATES; k++) {
      for (const name of ['candImage', 'candDepth', 'candAux']) this.ulr[`${name}${k}`] = { value: null };
    }
    this.materials = {
      recolour: shader(RECOLOUR_FS, { ...this.ulr, surface: { value: null }, surfaceDepth: { value: null },
        invProjection: { value: new THREE.Matrix4() }, viewC2w: { value: new THREE.Matrix4() },
        outSize: { value: new THREE.Vector2() } }),
      pull: shader(PULL_FS, { src: { value: null }, srcSize: { value: new THREE.Vector2() } }),
      push: shader(PUSH_FS, { level: { value: null }, coarse: { value: null }, size: { value: new THREE.Vector2() },
        coarsest: { value: false } }),
      composite: shader(COMPOSITE_FS, { base: { value: null }, baseDepth: { value: null }, subject: { value: null },
        subjectDepth: { value: null } }),
      show: shader(SHOW_FS, { image: { value: null }, box: { value: new THREE.Vector4() } }),
    };
  }

  // Decodes every frame's image (PNG) once, before the first view is drawn.
  async ready() {
    this.images = await Promise.all(this.frames.map((f) => createImageBitmap(new Blob([f.png], { type: 'image/png' }),
      { imageOrientation: 'none', premultiplyAlpha: 'none', colorSpaceConversion: 'none' })));
    const [w, h] = this.index.size, canvas = new OffscreenCanvas(w, h);
    const ctx = canvas.getContext('2d', { willReadFrequently: true });
    this.rgba = this.images.map((b) => {
      ctx.drawImage(b, 0, 0);
      return new Uint8Array(ctx.getImageData(0, 0, w, h).data.buffer);
    });
    return this;
  }

  // A w x h pixel block's vertex attributes: positions [w h 3], colours rgba [w h 4] (u8), labels [w h]; the
  // meshes of one block share them (one buffer each on the GPU).
  static attributes(positions, rgba, labels) {
    return { position: new THREE.BufferAttribute(positions, 3), rgba: new THREE.BufferAttribute(rgba, 4, true),
      label: new THREE.BufferAttribute(labels, 1) };
  }

  // The mesh of a w x h pixel block's `attributes` whose kept-face bits are set (merged: gridIndex).
  mesh(attributes, bits, w, h, uniforms, merge = false) {
    const g = new THREE.BufferGeometry();
    for (const [name, a] of Object.entries(attributes)) g.setAttribute(name, a);
    g.setIndex(new THREE.BufferAttribute(gridIndex(bits, w, h, merge), 1));
    const m = new THREE.Mesh(g, new THREE.ShaderMaterial({ glslVersion: THREE.GLSL3, vertexShader: MESH_VS,
      fragmentShader: MESH_FS, uniforms, side: THREE.DoubleSide }));
    m.frustumCulled = false;
    return m;
  }

  // Frame j's textures and meshes (static, moving, subject), made once.
  frame(j) {
    if (this.gpu.has(j)) return this.gpu.get(j);
    const f = this.frames[j];
    const colour = new THREE.Texture(this.images[j]);
    colour.flipY = false;
    colour.minFilter = colour.magFilter = THREE.LinearFilter; // bilinear where it colours another view's point
    colour.generateMipmaps = false;
    colour.needsUpdate = true;
    const depth = dataTexture(f.depth, f.w, f.h, THREE.RedFormat, THREE.HalfFloatType);
    const weights = new Uint8Array(4 * f.w * f.h);
    for (let k = 0; k < f.w * f.h; k++) { weights[4 * k] = f.weight[k]; weights[4 * k + 1] = f.sharp[k]; }
    const aux = dataTexture(weights, f.w, f.h, THREE.RGBAFormat, THREE.UnsignedByteType);
    aux.minFilter = aux.magFilter = THREE.LinearFilter;
    const base = (flag) => ({ flag: { value: flag }, depthScale: { value: 1 }, isSubject: { value: false },
      shift: { value: Array.from({ length: MAX_LABELS }, () => new THREE.Vector3()) }, image: { value: colour },
      gridSize: { value: new THREE.Vector2(f.w, f.h) } });
    const attrs = LiveScene.attributes(lifted(f.depth, f.w, f.h, this.cams[j], f), this.rgba[j],
      new Float32Array(f.w * f.h));
    const out = { static: this.mesh(attrs, f.static, f.w, f.h, base(1), true),
      moving: this.mesh(attrs, f.moving, f.w, f.h, base(0.5)), subject: null, colour, depth, aux,
      textures: [colour, depth, aux] };
    const s = f.subject;
    if (s) { // the box's pixels: the frame's colours with the layer's alpha, its labels
      const rgba = new Uint8Array(4 * s.w * s.h), label = new Float32Array(s.w * s.h);
      for (let r = 0, k = 0; r < s.h; r++) {
        for (let c = 0; c < s.w; c++, k++) {
          const at = 4 * ((s.y0 + r) * f.w + s.x0 + c);
          rgba.set(this.rgba[j].subarray(at, at + 3), 4 * k);
          rgba[4 * k + 3] = s.alpha[k];
          label[k] = s.label[k];
        }
      }
      const u = { ...base(1), isSubject: { value: true },
        depthScale: { value: 1 / (1 + this.index.occlusion_tolerance) } };
      const box = LiveScene.attributes(lifted(s.depth, s.w, s.h, this.cams[j], f, s.x0, s.y0), rgba, label);
      out.subject = this.mesh(box, s.kept, s.w, s.h, u);
    }
    this.gpu.set(j, out);
    return out;
  }

  // Frame k's static mesh as far as it can fill frame j's holes: the triangles with a corner (or a pixel next to
  // one) that frame j does not draw itself: behind j's camera or off its image, where j's static mesh keeps no
  // face, or where j's depth there disagrees (the render's depth_agreement). The rest lies on j's own surface,
  // which the stencil keeps it out of anyway; in software WebGL the three hole-filling meshes drawn whole took
  // 60% of a view's time.
  holeFill(j, k) {
    const key = `${j}>${k}`;
    if (this.fills.has(key)) return this.fills.get(key);
    const fj = this.frames[j], fk = this.frames[k], W = fj.w, H = fj.h, gk = this.frame(k).static;
    if (!this.drawn.has(j)) this.drawn.set(j, keptPixels(fj.static, W, H)); // where j's static mesh has a face
    const drawn = this.drawn.get(j), e = new THREE.Matrix4().copy(this.cams[j]).invert().elements;
    const pts = gk.geometry.getAttribute('position').array, n = fk.w * fk.h, open = new Uint8Array(n);
    const { near, depth_tolerance: tol } = this.index.texture;
    for (let v = 0; v < n; v++) {
      const x = pts[3 * v], y = pts[3 * v + 1], z = pts[3 * v + 2];
      const cx = e[0] * x + e[4] * y + e[8] * z + e[12], cy = e[1] * x + e[5] * y + e[9] * z + e[13];
      const d = -(e[2] * x + e[6] * y + e[10] * z + e[14]);
      const u = Math.floor(fj.fx * cx / d + fj.cx), r = Math.floor(-fj.fy * cy / d + fj.cy);
      if (!(d > 0) || u < 1 || r < 1 || u >= W - 1 || r >= H - 1) { open[v] = 1; continue; }
      const p = r * W + u, seen = HALF[fj.depth[p]];
      open[v] = !drawn[p] || !(seen > 0) || Math.abs(2 * near * (1 / d - 1 / seen)) >= tol ? 1 : 0;
    }
    const grown = new Uint8Array(n); // a pixel's neighbours too: j's mesh ends a pixel short of its last one
    for (let r = 0; r < fk.h; r++) {
      for (let c = 0; c < fk.w; c++) {
        if (!open[r * fk.w + c]) continue;
        for (let dr = -1; dr <= 1; dr++) {
          for (let dc = -1; dc <= 1; dc++) {
            const rr = r + dr, cc = c + dc;
            if (rr >= 0 && cc >= 0 && rr < fk.h && cc < fk.w) grown[rr * fk.w + cc] = 1;
          }
        }
      }
    }
    const all = gk.geometry.getIndex().array, keep = [];
    for (let t = 0; t < all.length; t += 3) {
      if (grown[all[t]] || grown[all[t + 1]] || grown[all[t + 2]]) keep.push(all[t], all[t + 1], all[t + 2]);
    }
    const g = new THREE.BufferGeometry();
    for (const [name, a] of Object.entries(gk.geometry.attributes)) g.setAttribute(name, a);
    g.setIndex(new THREE.BufferAttribute(all.constructor.from(keep), 1));
    const m = new THREE.Mesh(g, gk.material);
    m.frustumCulled = false;
    this.fills.set(key, m);
    return m;
  }

  // The k frames whose cameras see the point c2w looks at (at the typical depth) from the directions nearest its
  // own, nearest first (SourceFrames.nearest).
  nearest(c2w, k) {
    const eye = new THREE.Vector3().setFromMatrixPosition(c2w);
    const forward = new THREE.Vector3().setFromMatrixColumn(c2w, 2).negate().normalize();
    const at = eye.clone().addScaledVector(forward, this.index.typical_depth);
    const toEye = at.clone().sub(eye);
    return this.centres.map((c, j) => [angle(toEye, at.clone().sub(c)), j]).sort((a, b) => a[0] - b[0])
      .slice(0, k).map(([, j]) => j);
  }

  nearestInTime(t) {
    let best = 0;
    this.frames.forEach((f, j) => { if (Math.abs(f.time - t) < Math.abs(this.frames[best].time - t)) best = j; });
    return best;
  }

  // The subject's frame at time t and each label's shift toward the neighbouring frame (SubjectLayer.draw).
  subjectAt(t) {
    const times = this.frames.map((f) => f.time);
    const tc = Math.min(Math.max(t, times[0]), times[times.length - 1]);
    const m = this.nearestInTime(tc);
    const j = m + (tc > times[m] ? 1 : -1);
    const other = j >= 0 && j < times.length ? j : m;
    const share = other !== m && tc !== times[m] ? Math.abs(tc - times[m]) / Math.abs(times[other] - times[m]) : 0;
    const shift = Array.from({ length: MAX_LABELS }, () => new THREE.Vector3());
    const here = this.frames[m].centroids, there = this.frames[other].centroids;
    for (const [id, c] of Object.entries(here)) {
      if (!there[id] || Number(id) >= MAX_LABELS) continue;
      shift[Number(id)].fromArray(there[id]).sub(new THREE.Vector3(...c)).multiplyScalar(share);
    }
    return { m, shift };
  }

  sized(w, h) {
    if (this.targets?.w === w && this.targets?.h === h) return this.targets;
    this.disposeTargets();
    const levels = [{ w, h }];
    while (levels.length <= PYRAMID_LEVELS && Math.min(levels.at(-1).w, levels.at(-1).h) >= 2) {
      levels.push({ w: Math.ceil(levels.at(-1).w / 2), h: Math.ceil(levels.at(-1).h / 2) });
    }
    const type = this.type;
    this.targets = { w, h, levels, surface: target(w, h, type, { depth: true }),
      subject: target(w, h, type, { depth: true }), recoloured: target(w, h, type),
      pull: levels.slice(1).map((l) => target(l.w, l.h, type)),
      push: levels.map((l) => target(l.w, l.h, type, { linear: true })),
      out: target(w, h, THREE.UnsignedByteType, { linear: true }) };
    return this.targets;
  }

  pass(material, to) {
    this.quad.material = material;
    this.renderer.setRenderTarget(to);
    this.renderer.render(this.quadScene, this.quadCamera);
  }

  // Draws the view through c2w (Matrix4, the scene's world frame, OpenGL axes) with vertical field of view fov
  // (degrees) at time t into a w x h picture; returns its render target (`out`).
  render(c2w, fov, t, w, h) {
    const r = this.renderer, T = this.sized(w, h);
    const cam = this.camera;
    cam.fov = fov;
    cam.aspect = w / h;
    cam.near = 0.01 * this.index.typical_depth;
    cam.far = 1000 * this.index.typical_depth;
    cam.updateProjectionMatrix();
    cam.matrix.copy(c2w);
    cam.matrixWorld.copy(c2w);
    cam.matrixWorldInverse.copy(c2w).invert();
    const keep = { autoClear: r.autoClear, target: r.getRenderTarget(), clear: r.getClearColor(new THREE.Color()),
      alpha: r.getClearAlpha() };
    r.autoClear = false;
    r.setClearColor(0x000000, 0);
    // the surface: the nearest frame's static mesh, the others' only where it left holes, the movers over both
    const candidates = Math.min(CANDIDATES, this.index.texture.candidates);
    const ranked = this.nearest(c2w, Math.max(this.index.meshes, candidates));
    const near = ranked.slice(0, this.index.meshes), cands = ranked.slice(0, candidates);
    const n = this.nearestInTime(t);
    const u = this.ulr;
    u.candCount.value = cands.length;
    u.eye.value.setFromMatrixPosition(c2w);
    cands.forEach((j, k) => {
      const g = this.frame(j), f = this.frames[j];
      u.candW2c.value[k].copy(this.cams[j]).invert();
      u.candIntr.value[k].set(f.fx, f.fy, f.cx, f.cy);
      u.candCentre.value[k].copy(this.centres[j]);
      u[`candImage${k}`].value = g.colour;
      u[`candDepth${k}`].value = g.depth;
      u[`candAux${k}`].value = g.aux;
    });
    this.meshScene.clear();
    near.forEach((j, k) => {
      const m = k === 0 ? this.frame(j).static : this.holeFill(near[0], j);
      Object.assign(m.material, { stencilWrite: true, stencilRef: 1,
        stencilFunc: k === 0 ? THREE.AlwaysStencilFunc : THREE.NotEqualStencilFunc,
        stencilZPass: k === 0 ? THREE.ReplaceStencilOp : THREE.KeepStencilOp });
      m.renderOrder = k === 0 ? 0 : 1;
      this.meshScene.add(m);
    });
    const mover = this.frame(n).moving;
    mover.renderOrder = 2;
    this.meshScene.add(mover);
    r.setRenderTarget(T.surface);
    r.clear(true, true, true);
    r.render(this.meshScene, cam);
    // the static pixels recoloured from the candidate frames
    const rc = this.materials.recolour.uniforms;
    rc.surface.value = T.surface.texture;
    rc.surfaceDepth.value = T.surface.depthTexture;
    rc.invProjection.value.copy(cam.projectionMatrixInverse);
    rc.viewC2w.value.copy(c2w);
    rc.outSize.value.set(w, h);
    this.pass(this.materials.recolour, T.recoloured);
    // holes: pull (weighted means down the pyramid), then push (each level's holes from the coarser one)
    const pull = this.materials.pull.uniforms;
    let src = T.recoloured;
    T.pull.forEach((to, k) => {
      pull.src.value = src.texture;
      pull.srcSize.value.set(T.levels[k].w, T.levels[k].h);
      this.pass(this.materials.pull, to);
      src = to;
    });
    const push = this.materials.push.uniforms;
    for (let k = T.levels.length - 1; k >= 0; k--) {
      push.level.value = k === 0 ? T.recoloured.texture : T.pull[k - 1].texture;
      push.coarse.value = k === T.levels.length - 1 ? null : T.push[k + 1].texture;
      push.coarsest.value = k === T.levels.length - 1;
      push.size.value.set(T.levels[k].w, T.levels[k].h);
      this.pass(this.materials.push, T.push[k]);
    }
    // the subject layer, its own nearest surface at each pixel, then over the filled picture where not hidden
    const { m, shift } = this.subjectAt(t);
    const subject = this.frame(m).subject;
    this.meshScene.clear();
    if (subject) {
      subject.material.uniforms.shift.value = shift;
      this.meshScene.add(subject);
    }
    r.setRenderTarget(T.subject);
    r.clear(true, true, true);
    r.render(this.meshScene, cam);
    const c = this.materials.composite.uniforms;
    c.base.value = T.push[0].texture;
    c.baseDepth.value = T.surface.depthTexture;
    c.subject.value = T.subject.texture;
    c.subjectDepth.value = T.subject.depthTexture;
    this.pass(this.materials.composite, T.out);
    r.setRenderTarget(keep.target);
    r.setClearColor(keep.clear, keep.alpha);
    r.autoClear = keep.autoClear;
    return T.out;
  }

  // The picture `render` drew, shown in the canvas (letterboxed to its aspect, as a player shows a shot).
  show(out) {
    const r = this.renderer, size = r.getDrawingBufferSize(new THREE.Vector2());
    const s = Math.min(size.x / out.width, size.y / out.height);
    const w = out.width * s, h = out.height * s;
    this.materials.show.uniforms.image.value = out.texture;
    this.materials.show.uniforms.box.value.set((size.x - w) / 2, (size.y - h) / 2, w, h);
    const keep = { colour: r.getClearColor(new THREE.Color()), alpha: r.getClearAlpha(), autoClear: r.autoClear };
    r.setRenderTarget(null);
    r.setClearColor(0x000000, 1);
    r.clear(true, true, true); // the bars beside the picture, black; the pass below clears nothing again
    r.autoClear = false;
    this.pass(this.materials.show, null);
    r.setClearColor(keep.colour, keep.alpha);
    r.autoClear = keep.autoClear;
  }

  // The picture `render` drew as RGBA bytes, top row first.
  pixels(out) {
    const w = out.width, h = out.height, raw = new Uint8Array(4 * w * h), rows = new Uint8Array(4 * w * h);
    this.renderer.readRenderTargetPixels(out, 0, 0, w, h, raw);
    for (let y = 0; y < h; y++) rows.set(raw.subarray(4 * w * (h - 1 - y), 4 * w * (h - y)), 4 * w * y);
    return rows;
  }

  disposeTargets() {
    if (!this.targets) return;
    const { surface, recoloured, subject, pull, push, out } = this.targets;
    for (const t of [surface, recoloured, subject, ...pull, ...push, out]) { t.depthTexture?.dispose(); t.dispose(); }
    this.targets = null;
  }

  dispose() {
    this.disposeTargets();
    for (const g of this.gpu.values()) {
      for (const m of [g.static, g.moving, g.subject]) if (m) { m.geometry.dispose(); m.material.dispose(); }
      g.textures.forEach((t) => t.dispose());
    }
    Object.values(this.materials).forEach((m) => m.dispose());
    this.images?.forEach((b) => b.close());
  }
}
