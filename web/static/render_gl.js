// The WebGL2 renderer of a facecast face, with the 2D-canvas renderer as its fallback.
//
//   createRenderer(canvas, faceModel, {width, height}) -> {render(frame), readPixels(), finish(), kind, width, height}
//     canvas:    an HTMLCanvasElement (or OffscreenCanvas); it is resized to width x height,
//                or to the plate's size when the model has a background plate;
//     faceModel: facemodel.js faceModelOf(readModelFile(...));
//     frame:     {pts, pose: Float64Array(4) (a, b, tx, ty), c: Float64Array,
//                 segments: [Float64Array | null]} as the bitstream decoder returns it;
//     render(frame) draws it; readPixels() -> Uint8Array RGBA, rows top to bottom;
//     finish() waits until the frame is drawn (benchmarks time render + finish);
//     kind: 'webgl2', or '2d' (render_2d.js) when the canvas gives no WebGL2 context or
//           the model's tables or the canvas exceed the GPU's texture or viewport size;
//     bad frames (a pose not of 4 numbers, more weights than the model has, NaN) throw
//     RangeError naming the field;
//     option force2d: true takes the 2D renderer even where WebGL2 is there (tests).
//
// What runs where, and why. Per frame the CPU computes the posed landmarks, the triangle
// index of every pixel of the face's window (cv2.fillConvexPoly's fill rule, so the face
// covers exactly the pixels the Python renderer covers) and the reference texture
// (mean + basis c: 3N x t multiply-adds, ~1.5 M for GRID, a few ms in JS); the GPU does
// the per-pixel work: each pixel's affine map into the texture, the clip to its
// triangle's box, cv2's bicubic (float32 weights of the exact fraction, a zero border,
// rounded half to even: render_2d.js remapCubic), then the plate composite in integers. Both renderers therefore
// differ from the Python one only by float rounding: on GRID most frames are identical and
// the rest at 87 dB face PSNR or more (benchmarks/bench_web_render.py).
// The texture stays on the CPU because it is cheap there (1.6-8 ms a frame for GRID under
// load, measured by the same benchmark) and a GPU version would need a float render
// target and another pass. Only the face's window is shaded (scissor); the rest of the
// canvas is a clear (grey) or a blit (the plate), since software GL pays per fragment.
// Segment sub-models (full models only; a codec model has none) are composited on the
// CPU over the read-back frame, which costs a read-back and an upload per such frame.

import { frameGeometry, faceTexture } from './facemodel.js';
import { createRenderer2d, canvasSize, background, renderSegmentsInto } from './render_2d.js';

const VERTEX = `#version 300 es
in vec2 aPos;
void main() { gl_Position = vec4(aPos, 0.0, 1.0); }`;

// The 16 taps of the bicubic, unrolled (SwiftShader runs loops and dynamic indexing slowly).
const FAST_TAPS = [0, 1, 2, 3].map((k1) => ['x', 'y', 'z', 'w'].map((c, k2) =>
  `    sum += vec4(texelFetch(uTex, ivec2(x + ${k2}, y + ${k1}), 0)) * (cy[${k1}] * cx.${c});`).join('\n')).join('\n');

const FRAGMENT = `#version 300 es
precision highp float;
precision highp int;
precision highp isampler2D;
precision highp usampler2D;
uniform isampler2D uIndex;   // triangle of each window pixel, -1 outside
uniform sampler2D uTable;    // per triangle (row): a0 a1 a2 a3 | a4 a5 bx0 bx1 | by0 by1 - -
uniform usampler2D uTex;     // reference texture RGBA (A: the plate's face opacity)
uniform usampler2D uBack;    // background: grey or the plate
uniform ivec4 uBox;          // window x0, y0, width, height (width 0: no face)
uniform int uHeight;
uniform ivec2 uTexSize;
uniform bool uPlate;
out vec4 colour;

// cv2 interpolateCubic (A = -0.75): the weights of the 4 taps at fraction x
vec4 cubic(float x) {
  const float A = -0.75;
  float x1 = x + 1.0;
  float c0 = ((A * x1 - 5.0 * A) * x1 + 8.0 * A) * x1 - 4.0 * A;
  float c1 = ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
  float y = 1.0 - x;
  float c2 = ((A + 2.0) * y - (A + 3.0)) * y * y + 1.0;
  return vec4(c0, c1, c2, 1.0 - c0 - c1 - c2);
}

void main() {
  ivec2 p = ivec2(gl_FragCoord.xy);
  p.y = uHeight - 1 - p.y;                       // image rows run down
  uvec4 back = texelFetch(uBack, p, 0);
  colour = vec4(vec3(back.rgb) / 255.0, 1.0);
  ivec2 q = p - uBox.xy;
  if (q.x < 0 || q.y < 0 || q.x >= uBox.z || q.y >= uBox.w) return;
  int t = texelFetch(uIndex, q, 0).r;
  if (t < 0) return;
  vec4 r0 = texelFetch(uTable, ivec2(0, t), 0);
  vec4 r1 = texelFetch(uTable, ivec2(1, t), 0);
  vec4 r2 = texelFetch(uTable, ivec2(2, t), 0);
  float xs = float(p.x);
  float ys = float(p.y);
  float mx = clamp(r0.x * xs + r0.y * ys + r0.z, r1.z, r1.w);
  float my = clamp(r0.w * xs + r1.x * ys + r1.y, r2.x, r2.y);
  float fx = floor(mx);
  float fy = floor(my);
  int x = int(fx) - 1;
  int y = int(fy) - 1;
  vec4 cx = cubic(mx - fx);
  vec4 cy = cubic(my - fy);
  vec4 sum = vec4(0.0);
  if (x >= 0 && y >= 0 && x + 3 < uTexSize.x && y + 3 < uTexSize.y) {
    // all 16 taps inside the texture (nearly every pixel): unrolled, no bounds tests
${FAST_TAPS}
  } else if (!(x >= uTexSize.x || x + 4 <= 0 || y >= uTexSize.y || y + 4 <= 0)) {
    for (int k1 = 0; k1 < 4; k1++) {
      int yy = y + k1;
      if (yy < 0 || yy >= uTexSize.y) continue;
      for (int k2 = 0; k2 < 4; k2++) {
        int xx = x + k2;
        if (xx < 0 || xx >= uTexSize.x) continue;
        sum += vec4(texelFetch(uTex, ivec2(xx, yy), 0)) * (cy[k1] * cx[k2]);
      }
    }
  }
  ivec4 v = ivec4(clamp(roundEven(sum), 0.0, 255.0));
  ivec3 rgb = v.rgb;
  if (uPlate) rgb = (ivec3(back.rgb) * (255 - v.a) + v.rgb * v.a + 127) / 255;
  colour = vec4(vec3(rgb) / 255.0, 1.0);
}`;

function compile(gl, type, source) {
  const s = gl.createShader(type);
  gl.shaderSource(s, source);
  gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(`render_gl: shader: ${gl.getShaderInfoLog(s)}`);
  return s;
}

function texture(gl, unit) {
  const tex = gl.createTexture();
  gl.activeTexture(gl.TEXTURE0 + unit);
  gl.bindTexture(gl.TEXTURE_2D, tex);
  for (const [k, v] of [[gl.TEXTURE_MIN_FILTER, gl.NEAREST], [gl.TEXTURE_MAG_FILTER, gl.NEAREST],
    [gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE], [gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE]]) gl.texParameteri(gl.TEXTURE_2D, k, v);
  return tex;
}

/**
 * Whether this GPU's textures and viewport hold the model's tables and the canvas (asked
 * of a throwaway context, so that the caller's canvas can still take a 2D one if not):
 * a real face has ~100 triangles and a ~150 px reference image, far inside any limit.
 */
function fitsTheGpu(fm, W, H) {
  const probe = typeof OffscreenCanvas !== 'undefined' ? new OffscreenCanvas(1, 1) : document.createElement('canvas');
  const gl = probe.getContext('webgl2');
  if (!gl) return true;                    // the caller's canvas will give none either
  const most = gl.getParameter(gl.MAX_TEXTURE_SIZE);
  const dims = gl.getParameter(gl.MAX_VIEWPORT_DIMS);
  const fits = fm.triangles.length / 3 <= most && fm.refWidth <= most && fm.refHeight <= most
    && W <= Math.min(most, dims[0]) && H <= Math.min(most, dims[1]);
  const lose = gl.getExtension('WEBGL_lose_context');
  if (lose) lose.loseContext();            // browsers hold only a few contexts at once
  return fits;
}

/** The renderer for `canvas` (see the top of this module). */
export function createRenderer(canvas, faceModel, { width, height, force2d = false } = {}) {
  const [W, H] = canvasSize(faceModel, width, height);
  const gl = force2d || !fitsTheGpu(faceModel, W, H) ? null : canvas.getContext('webgl2', {
    antialias: false, preserveDrawingBuffer: true, premultipliedAlpha: false, alpha: false, depth: false,
    stencil: false });
  if (!gl) return createRenderer2d(canvas, faceModel, { width, height });
  canvas.width = W; canvas.height = H;
  const prog = gl.createProgram();
  gl.attachShader(prog, compile(gl, gl.VERTEX_SHADER, VERTEX));
  gl.attachShader(prog, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT));
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(`render_gl: link: ${gl.getProgramInfoLog(prog)}`);
  gl.useProgram(prog);
  const buf = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, buf);
  gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 1, -1, -1, 1, 1, 1]), gl.STATIC_DRAW);
  const loc = gl.getAttribLocation(prog, 'aPos');
  gl.enableVertexAttribArray(loc);
  gl.vertexAttribPointer(loc, 2, gl.FLOAT, false, 0, 0);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  const u = (name) => gl.getUniformLocation(prog, name);
  const units = { uIndex: 0, uTable: 1, uTex: 2, uBack: 4 };
  const tex = {};
  for (const [name, unit] of Object.entries(units)) { tex[name] = texture(gl, unit); gl.uniform1i(u(name), unit); }
  // static: the background
  const base = new Uint8Array(background(faceModel, W, H).buffer);
  const uploadBack = (rgba) => {
    gl.activeTexture(gl.TEXTURE4);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8UI, W, H, 0, gl.RGBA_INTEGER, gl.UNSIGNED_BYTE, rgba);
  };
  uploadBack(base);
  // Outside the face's window a frame is the background alone: a clear (grey) or a blit of
  // the plate, then the shader runs on the window only (scissor). Software GL pays for
  // every fragment, so this is most of the frame time saved.
  let plateFbo = null;
  if (faceModel.plate) {
    const plateTex = texture(gl, 5);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8, W, H, 0, gl.RGBA, gl.UNSIGNED_BYTE, base);
    plateFbo = gl.createFramebuffer();
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, plateFbo);
    gl.framebufferTexture2D(gl.READ_FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, plateTex, 0);
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, null);
  }
  function paintBackground() {
    if (plateFbo) {
      gl.bindFramebuffer(gl.READ_FRAMEBUFFER, plateFbo);
      gl.blitFramebuffer(0, 0, W, H, 0, H, W, 0, gl.COLOR_BUFFER_BIT, gl.NEAREST);   // rows run down
      gl.bindFramebuffer(gl.READ_FRAMEBUFFER, null);
    } else {
      gl.clearColor(128 / 255, 128 / 255, 128 / 255, 1);
      gl.clear(gl.COLOR_BUFFER_BIT);
    }
  }
  gl.uniform1i(u('uHeight'), H);
  gl.uniform2i(u('uTexSize'), faceModel.refWidth, faceModel.refHeight);
  gl.uniform1i(u('uPlate'), faceModel.plate ? 1 : 0);
  gl.viewport(0, 0, W, H);
  const state = {};
  let backIsBase = true;
  const T = faceModel.triangles.length / 3;

  function draw(geo) {
    gl.uniform4i(u('uBox'), geo ? geo.box[0] : 0, geo ? geo.box[1] : 0, geo ? geo.w : 0, geo ? geo.h : 0);
    gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
  }

  function readPixels() {
    const raw = new Uint8Array(W * H * 4);
    gl.readPixels(0, 0, W, H, gl.RGBA, gl.UNSIGNED_BYTE, raw);
    const out = new Uint8Array(W * H * 4);
    for (let y = 0; y < H; y++) out.set(raw.subarray((H - 1 - y) * W * 4, (H - y) * W * 4), y * W * 4);
    return out;
  }

  return {
    kind: 'webgl2',
    width: W,
    height: H,
    render(frame) {
      if (!backIsBase) { uploadBack(base); backIsBase = true; }
      const geo = frameGeometry(faceModel, frame.pose, frame.c, W, H, state);
      if (geo) {
        state.tex = faceTexture(faceModel, frame.c, state.tex);
        gl.activeTexture(gl.TEXTURE0);
        gl.texImage2D(gl.TEXTURE_2D, 0, gl.R32I, geo.w, geo.h, 0, gl.RED_INTEGER, gl.INT, geo.index);
        gl.activeTexture(gl.TEXTURE1);
        gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, 3, T, 0, gl.RGBA, gl.FLOAT, geo.table);
        gl.activeTexture(gl.TEXTURE2);
        gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8UI, faceModel.refWidth, faceModel.refHeight, 0,
          gl.RGBA_INTEGER, gl.UNSIGNED_BYTE, state.tex);
      }
      paintBackground();
      if (geo) {
        gl.enable(gl.SCISSOR_TEST);
        gl.scissor(geo.box[0], H - geo.box[3], geo.w, geo.h);
        draw(geo);
        gl.disable(gl.SCISSOR_TEST);
      }
      const open = (frame.segments || []).some((w, k) => w && k < faceModel.segments.length);
      if (geo && open) {
        // segments: composite on the CPU over the whole-face frame, then show the result
        const rgba = readPixels();
        renderSegmentsInto(faceModel, frame, geo.lm, rgba, W, H, state);
        uploadBack(rgba);
        backIsBase = false;
        draw(null);
      }
    },
    readPixels,
    finish() {
      // wait until the GPU has drawn the frame (a 1-pixel read blocks on it): for timing
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(4));
    },
  };
}
