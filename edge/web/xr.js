// The immersive AR session: passthrough behind, the guidance panel as a textured quad in front of the
// demonstrator (head-locked, a little below the line of sight, where the eyes rest while working at a
// table), and every XR frame's poses handed to the WebXR pose source. The render loop never waits on
// anything: the panel texture is re-uploaded only when its content changed, and the network is only
// ever touched through the link's non-blocking queue.

const VS = `
attribute vec2 a_pos;
uniform mat4 u_mvp;
varying vec2 v_uv;
void main() {
  v_uv = vec2(a_pos.x + 0.5, 0.5 - a_pos.y);
  gl_Position = u_mvp * vec4(a_pos, 0.0, 1.0);
}`;

const FS = `
precision mediump float;
uniform sampler2D u_tex;
varying vec2 v_uv;
void main() { gl_FragColor = texture2D(u_tex, v_uv); }`;

// column-major 4x4 matrices (what WebXR hands out)
function mul(a, b) {
  const o = new Float32Array(16);
  for (let c = 0; c < 4; c++) {
    for (let r = 0; r < 4; r++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
  }
  return o;
}

function translateScale(x, y, z, sx, sy) {
  const m = new Float32Array(16);
  m[0] = sx; m[5] = sy; m[10] = 1; m[15] = 1;
  m[12] = x; m[13] = y; m[14] = z;
  return m;
}

function rotX(a) {
  const m = new Float32Array(16);
  const c = Math.cos(a);
  const s = Math.sin(a);
  m[0] = 1; m[5] = c; m[6] = s; m[9] = -s; m[10] = c; m[15] = 1;
  return m;
}

export const PANEL = { distance: 0.8, drop: 0.16, width: 0.44 }; // metres in front / below the eyes

export function xrSupported() {
  return !!(navigator.xr && navigator.xr.isSessionSupported);
}

export async function arAvailable() {
  if (!xrSupported()) return false;
  try {
    return await navigator.xr.isSessionSupported("immersive-ar");
  } catch (e) {
    return false;
  }
}

export class XRView {
  constructor(panel, source, onEnd) {
    this.panel = panel; // CanvasPanel
    this.source = source; // WebXRPoseSource
    this.onEnd = onEnd;
    this.session = null;
    this.beforeFrame = () => {};
  }

  async start() {
    const session = await navigator.xr.requestSession("immersive-ar", {
      requiredFeatures: ["local-floor"],
    });
    this.session = session;
    const canvas = document.createElement("canvas");
    const gl = canvas.getContext("webgl", { xrCompatible: true, alpha: true, antialias: true });
    this.gl = gl;
    await gl.makeXRCompatible();
    session.updateRenderState({ baseLayer: new XRWebGLLayer(session, gl, { alpha: true }) });
    this.ref = await session.requestReferenceSpace("local-floor");
    this.setupGL();
    session.addEventListener("end", () => {
      this.session = null;
      this.onEnd();
    });
    session.requestAnimationFrame((t, f) => this.frame(t, f));
  }

  end() {
    if (this.session) this.session.end();
  }

  setupGL() {
    const gl = this.gl;
    const sh = (type, src) => {
      const s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      return s;
    };
    const p = gl.createProgram();
    gl.attachShader(p, sh(gl.VERTEX_SHADER, VS));
    gl.attachShader(p, sh(gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(p);
    this.prog = p;
    this.loc = { pos: gl.getAttribLocation(p, "a_pos"), mvp: gl.getUniformLocation(p, "u_mvp"),
      tex: gl.getUniformLocation(p, "u_tex") };
    this.buf = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buf);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-0.5, -0.5, 0.5, -0.5, -0.5, 0.5, 0.5, 0.5]), gl.STATIC_DRAW);
    this.tex = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, this.tex);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
  }

  frame(time, frame) {
    const session = frame.session;
    session.requestAnimationFrame((t, f) => this.frame(t, f));
    this.source.frame(time, frame, this.ref); // poses first: nothing below may delay them
    this.beforeFrame();
    const gl = this.gl;
    if (this.panel.render(this.model)) {
      gl.bindTexture(gl.TEXTURE_2D, this.tex);
      gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, true);
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA, gl.RGBA, gl.UNSIGNED_BYTE, this.panel.canvas);
    }
    const viewer = frame.getViewerPose(this.ref);
    const layer = session.renderState.baseLayer;
    gl.bindFramebuffer(gl.FRAMEBUFFER, layer.framebuffer);
    gl.clearColor(0, 0, 0, 0);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    if (!viewer) return;
    const aspect = this.panel.canvas.height / this.panel.canvas.width;
    // head-locked: panel pose = viewer pose · tilt · offset (the quad faces the eyes)
    const local = mul(rotX(-Math.atan2(PANEL.drop, PANEL.distance)),
      translateScale(0, 0, -Math.hypot(PANEL.distance, PANEL.drop), PANEL.width, PANEL.width * aspect));
    const model = mul(viewer.transform.matrix, local);
    gl.useProgram(this.prog);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.ONE, gl.ONE_MINUS_SRC_ALPHA);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.buf);
    gl.enableVertexAttribArray(this.loc.pos);
    gl.vertexAttribPointer(this.loc.pos, 2, gl.FLOAT, false, 0, 0);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.tex);
    gl.uniform1i(this.loc.tex, 0);
    for (const view of viewer.views) {
      const vp = layer.getViewport(view);
      gl.viewport(vp.x, vp.y, vp.width, vp.height);
      const mvp = mul(view.projectionMatrix, mul(view.transform.inverse.matrix, model));
      gl.uniformMatrix4fv(this.loc.mvp, false, mvp);
      gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
    }
  }
}
