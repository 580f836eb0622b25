// eigenlight viewer: relights a PCA-compressed relightable image in WebGL2.
//
// Per pixel and colour channel c: C = base[slot][c] + Σ_k κ[px][c][k]·χ[slot][c][k],
// with slot the pixel's angle bin among those in use. χ comes from the light
// map L (radiance integrated per grid cell) and the exported rotated
// components φ(k, bin): χ(k, bin, c) = Σ_cells φ(k, bin)·L_c, base the same
// with the rotated mean. A joint colour model's components are coloured
// (planes φ_c) and its pixels hold one κ for the three channels:
// χ(k, bin, c) = Σ_cells φ_c(k, bin)·L_c and C = base[slot][c] + Σ_k κ[px][k]·χ[slot][c][k].
// χ is computed here each time the light changes; the fragment shader does
// the per-pixel sum.
//
// URL parameters: light=x,y,z | none, intensity=I, sky=NAME, rotate=DEG,
// exposure=EV, k=K, test=1 (only the canvas, 1:1, top left; the first frame's
// pixels are also logged to the console, for the browser tests),
// bench=N (time N frames with the eigen-numbers recomputed, show the median),
// selftest=interp&dirs=x,y,z;x,y,z…[&grid=model|Q,projection|…] (writes the
// directional-light interpolation weights as JSON into #selftest),
// zoom=Z (with test=1: the canvas is the image at zoom Z, of a tiled model
// the pyramid level that zoom shows), report=1 (log the first complete
// view's time since navigation, `eigenlight-view MS`, and with bench=N the
// median frame, `eigenlight-bench WHOLE CHI SUM` in ms, for the benchmark).
//
// A big coded model comes as a tile pyramid (`webp-pyramid`): the page
// fetches the tiles in view at the level the zoom needs (coarser ones fill
// in while finer ones load), keeps the most recently drawn within a GPU
// memory budget, and draws each tile as a scissored pass of the same shader.
//
// The tests read results from the console (`report`): decoding runs off the
// main thread, so a page dumped or photographed at the end of a virtual-time
// budget may not have finished on a loaded machine; a console line comes
// when the result exists.
'use strict';

(function () {
  const params = new URLSearchParams(location.search);
  const testMode = params.get('test') === '1';
  const selftest = params.get('selftest');
  const $ = (id) => document.getElementById(id);
  // One console line per result, for the tests: "eigenlight-KIND TEXT".
  const report = (kind, text) => {
    if (testMode || selftest || params.get('report') === '1') console.log(`eigenlight-${kind} ${text}`);
  };

  // ---------------------------------------------------------------- f16

  const F16 = (() => {
    const t = new Float32Array(65536);
    for (let h = 0; h < 65536; h++) {
      const s = h & 0x8000 ? -1 : 1;
      const e = (h >> 10) & 0x1f;
      const m = h & 0x3ff;
      let v;
      if (e === 0) v = m * Math.pow(2, -24);
      else if (e === 31) v = m ? NaN : Infinity;
      else v = (1 + m / 1024) * Math.pow(2, e - 15);
      t[h] = s * v;
    }
    return t;
  })();

  function halfToFloat(u16) {
    const out = new Float32Array(u16.length);
    for (let i = 0; i < u16.length; i++) out[i] = F16[u16[i]];
    return out;
  }

  // ---------------------------------------------------------------- grid
  // A re-implementation of src/grid.rs: the Q×Q raster with its inscribed
  // disc, map coordinates x right, y up, raster row 0 at the top.

  const HALF_PI = Math.PI / 2;

  function squareCentre(q, row, col) {
    const side = 2 / q;
    return [-1 + (col + 0.5) * side, 1 - (row + 0.5) * side];
  }

  class Grid {
    // rows, cols: raster position of every cell (in cell order).
    constructor(q, projection, rows, cols) {
      if (projection !== 'equidistant' && projection !== 'equal-area') {
        throw new Error('unknown grid projection ' + projection);
      }
      this.q = q;
      this.projection = projection;
      this.n = rows.length;
      this.square = new Int32Array(q * q).fill(-1);
      this.map = new Float64Array(this.n * 2);
      this.dirs = new Float64Array(this.n * 3);
      for (let i = 0; i < this.n; i++) {
        this.square[rows[i] * q + cols[i]] = i;
        const m = squareCentre(q, rows[i], cols[i]);
        this.map[2 * i] = m[0];
        this.map[2 * i + 1] = m[1];
        const d = this.mapToDirection(m);
        this.dirs.set(d, 3 * i);
      }
    }

    // The grid as src/grid.rs builds it: squares whose centre has r ≤ 1.
    static build(q, projection) {
      const rows = [];
      const cols = [];
      for (let row = 0; row < q; row++) {
        for (let col = 0; col < q; col++) {
          const m = squareCentre(q, row, col);
          if (Math.hypot(m[0], m[1]) <= 1 + 1e-12) {
            rows.push(row);
            cols.push(col);
          }
        }
      }
      return new Grid(q, projection, rows, cols);
    }

    theta(r) {
      if (this.projection === 'equidistant') return r * HALF_PI;
      return 2 * Math.asin(Math.min(1, Math.max(-1, r * Math.SQRT1_2)));
    }

    radius(theta) {
      if (this.projection === 'equidistant') return theta / HALF_PI;
      return Math.SQRT2 * Math.sin(theta / 2);
    }

    mapToDirection(m) {
      const r = Math.min(Math.hypot(m[0], m[1]), 1);
      const th = this.theta(r);
      const phi = Math.atan2(m[1], m[0]);
      return [Math.sin(th) * Math.cos(phi), Math.sin(th) * Math.sin(phi), Math.cos(th)];
    }

    directionToMap(d) {
      const n = Math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
      const th = Math.acos(Math.min(1, Math.max(-1, d[2] / n)));
      const r = this.radius(th);
      const rho = Math.hypot(d[0], d[1]);
      if (rho < 1e-15) return [0, 0];
      return [(r * d[0]) / rho, (r * d[1]) / rho];
    }

    cellAt(row, col) {
      if (row < this.q && col < this.q) {
        const c = this.square[row * this.q + col];
        return c < 0 ? null : c;
      }
      return null;
    }

    nearest(m) {
      let best = Infinity;
      let at = 0;
      for (let i = 0; i < this.n; i++) {
        const d = Math.pow(this.map[2 * i] - m[0], 2) + Math.pow(this.map[2 * i + 1] - m[1], 2);
        if (d < best) {
          best = d;
          at = i;
        }
      }
      return at;
    }

    // Bilinear weights over the raster of cell centres (HemisphereGrid::
    // interpolate_map): neighbours outside the disc dropped, the rest
    // renormalised; nearest cell when none is left.
    interpolateMap(m) {
      const q = this.q;
      const u = (m[0] + 1) * 0.5 * q - 0.5;
      const v = (1 - m[1]) * 0.5 * q - 0.5;
      const u0 = Math.floor(u);
      const v0 = Math.floor(v);
      const fu = u - u0;
      const fv = v - v0;
      const w = [];
      let total = 0;
      const rowsW = [[0, 1 - fv], [1, fv]];
      const colsW = [[0, 1 - fu], [1, fu]];
      for (const [dr, wr] of rowsW) {
        for (const [dc, wc] of colsW) {
          const weight = wr * wc;
          if (weight <= 1e-12) continue;
          const r = v0 + dr;
          const c = u0 + dc;
          if (r < 0 || c < 0) continue;
          const cell = this.cellAt(r, c);
          if (cell !== null) {
            w.push([cell, weight]);
            total += weight;
          }
        }
      }
      if (total <= 1e-12) return [[this.nearest(m), 1]];
      for (const p of w) p[1] /= total;
      return w;
    }

    // HemisphereGrid::interpolate: empty below the horizon.
    interpolate(d) {
      if (d[2] < 0) return [];
      return this.interpolateMap(this.directionToMap(d));
    }
  }

  // ---------------------------------------------------------------- light maps

  function rotateZ(d, angle) {
    const s = Math.sin(angle);
    const c = Math.cos(angle);
    return [c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]];
  }

  // LightMap::add_directional for a point light.
  function addDirectional(map, grid, d, rgb) {
    for (const [c, w] of grid.interpolate(d)) {
      map[3 * c] += w * rgb[0];
      map[3 * c + 1] += w * rgb[1];
      map[3 * c + 2] += w * rgb[2];
    }
  }

  function normalise(d) {
    const n = Math.hypot(d[0], d[1], d[2]);
    return [d[0] / n, d[1] / n, d[2] / n];
  }

  // A bundled sky turned by `angle` about +z: the sun exactly as
  // LightMap::from_sky places it; the sky itself moved cell by cell to the
  // turned direction with the same bilinear weights (an approximation that
  // keeps the total and is exact at angle 0).
  function skyLightMap(grid, sky, angle) {
    const map = new Float64Array(grid.n * 3);
    if (angle === 0) {
      map.set(sky.sky);
    } else {
      for (let i = 0; i < grid.n; i++) {
        const rgb = [sky.sky[3 * i], sky.sky[3 * i + 1], sky.sky[3 * i + 2]];
        if (rgb[0] === 0 && rgb[1] === 0 && rgb[2] === 0) continue;
        const d = [grid.dirs[3 * i], grid.dirs[3 * i + 1], grid.dirs[3 * i + 2]];
        addDirectional(map, grid, rotateZ(d, angle), rgb);
      }
    }
    const sun = sky.sun_rgb;
    if (sun[0] !== 0 || sun[1] !== 0 || sun[2] !== 0) {
      addDirectional(map, grid, rotateZ(sky.sun_direction, angle), sun);
    }
    return map;
  }

  // ---------------------------------------------------------------- eigen-numbers

  // Raw eigen-numbers of a light map: [slot][c][k], k < P the components,
  // k = P the mean term. Over the non-zero cells only when they are few (a
  // directional light touches at most four); else dense, four rows at a
  // time so each light value loaded serves four components.
  function rawChi(model, map) {
    if (model.planes === 3) return rawChiJoint(model, map);
    const { slots, P, N, rotated } = model;
    const P1 = P + 1;
    const out = new Float64Array(slots * 3 * P1);
    const put = (row, r, g, b) => {
      const s = (row / P1) | 0;
      const k = row - s * P1;
      out[s * 3 * P1 + k] = r;
      out[(s * 3 + 1) * P1 + k] = g;
      out[(s * 3 + 2) * P1 + k] = b;
    };
    const rows = slots * P1;
    const nz = [];
    for (let i = 0; i < N; i++) {
      if (map[3 * i] !== 0 || map[3 * i + 1] !== 0 || map[3 * i + 2] !== 0) nz.push(i);
    }
    if (nz.length === 0) return out;
    if (nz.length * 4 < N) {
      for (let row = 0; row < rows; row++) {
        const at = row * N;
        let r = 0;
        let g = 0;
        let b = 0;
        for (const i of nz) {
          const v = rotated[at + i];
          r += v * map[3 * i];
          g += v * map[3 * i + 1];
          b += v * map[3 * i + 2];
        }
        put(row, r, g, b);
      }
      return out;
    }
    const R = new Float64Array(N);
    const G = new Float64Array(N);
    const B = new Float64Array(N);
    for (let i = 0; i < N; i++) {
      R[i] = map[3 * i];
      G[i] = map[3 * i + 1];
      B[i] = map[3 * i + 2];
    }
    let row = 0;
    for (; row + 4 <= rows; row += 4) {
      const a0 = row * N;
      const a1 = a0 + N;
      const a2 = a1 + N;
      const a3 = a2 + N;
      let r0 = 0, g0 = 0, b0 = 0, r1 = 0, g1 = 0, b1 = 0;
      let r2 = 0, g2 = 0, b2 = 0, r3 = 0, g3 = 0, b3 = 0;
      for (let i = 0; i < N; i++) {
        const lr = R[i];
        const lg = G[i];
        const lb = B[i];
        let v = rotated[a0 + i];
        r0 += v * lr; g0 += v * lg; b0 += v * lb;
        v = rotated[a1 + i];
        r1 += v * lr; g1 += v * lg; b1 += v * lb;
        v = rotated[a2 + i];
        r2 += v * lr; g2 += v * lg; b2 += v * lb;
        v = rotated[a3 + i];
        r3 += v * lr; g3 += v * lg; b3 += v * lb;
      }
      put(row, r0, g0, b0);
      put(row + 1, r1, g1, b1);
      put(row + 2, r2, g2, b2);
      put(row + 3, r3, g3, b3);
    }
    for (; row < rows; row++) {
      const at = row * N;
      let r = 0;
      let g = 0;
      let b = 0;
      for (let i = 0; i < N; i++) {
        const v = rotated[at + i];
        r += v * R[i];
        g += v * G[i];
        b += v * B[i];
      }
      put(row, r, g, b);
    }
    return out;
  }

  // rawChi of a joint colour model: rotated is [slot][P + 1][3][N], and
  // plane c of a component meets only channel c of the light, so each
  // χ(k, c) is one row's dot product with L_c (over the non-zero cells only
  // when they are few).
  function rawChiJoint(model, map) {
    const { slots, P, N, rotated } = model;
    const P1 = P + 1;
    const out = new Float64Array(slots * 3 * P1);
    const nz = [];
    for (let i = 0; i < N; i++) {
      if (map[3 * i] !== 0 || map[3 * i + 1] !== 0 || map[3 * i + 2] !== 0) nz.push(i);
    }
    if (nz.length === 0) return out;
    const sparse = nz.length * 4 < N;
    const L = [0, 1, 2].map((c) => {
      const l = new Float64Array(N);
      for (let i = 0; i < N; i++) l[i] = map[3 * i + c];
      return l;
    });
    for (let s = 0; s < slots; s++) {
      for (let k = 0; k < P1; k++) {
        for (let c = 0; c < 3; c++) {
          const at = ((s * P1 + k) * 3 + c) * N;
          const l = L[c];
          let x = 0;
          if (sparse) {
            for (const i of nz) x += rotated[at + i] * l[i];
          } else {
            for (let i = 0; i < N; i++) x += rotated[at + i] * l[i];
          }
          out[(s * 3 + c) * P1 + k] = x;
        }
      }
    }
    return out;
  }

  // The χ texture: per slot (row) 3G texels of four χ each (channel c,
  // group j at column c·G + j), then one texel with the constant terms.
  // χ past K are zero; 8-bit coefficients fold scale and offset in, as the
  // Rust kernel does (the texture gives code/255).
  // A coded model's scale and offset are per cluster ([K][P]): each slot
  // belongs to one cluster (slotCluster), whose pair it folds in.
  function chiTexture(model, raws, K, out) {
    const { slots, P, G, texW, scale, offset, slotCluster } = model;
    const P1 = P + 1;
    out.fill(0);
    for (let s = 0; s < slots; s++) {
      const at = slotCluster ? slotCluster[s] * P : 0;
      for (let c = 0; c < 3; c++) {
        let base = 0;
        for (const raw of raws) base += raw[(s * 3 + c) * P1 + P];
        for (let k = 0; k < K; k++) {
          let x = 0;
          for (const raw of raws) x += raw[(s * 3 + c) * P1 + k];
          if (scale) {
            base += offset[at + k] * x;
            x *= scale[at + k] * 255;
          }
          out[(s * texW + c * G + (k >> 2)) * 4 + (k & 3)] = x;
        }
        out[(s * texW + 3 * G) * 4 + c] = base;
      }
    }
    return out;
  }

  // ---------------------------------------------------------------- WebGL2

  const VERTEX = `#version 300 es
void main() {
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}`;

  const FRAGMENT = `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2D;
precision highp sampler2DArray;
precision highp usampler2D;
uniform sampler2DArray uCoeffs;
uniform usampler2D uSlots;
uniform sampler2D uChi;
uniform int uGroups;
uniform int uG;
// Coefficient layer of channel c, group j: c·uSetStride + j (uSetStride = G
// for per-channel models, 0 for joint colour ones: one set for all three).
uniform int uSetStride;
// The image's size; the tile's origin and size in its level's pixels, and
// the level's scale (2^level full-resolution pixels a side per pixel).
uniform ivec2 uImage;
uniform ivec2 uTileOrigin;
uniform ivec2 uSize;
uniform float uLevelScale;
uniform vec2 uOffset;
uniform float uZoom;
uniform float uCanvasH;
uniform float uGain;
uniform int uSrgb;
out vec4 outColor;

vec3 srgb(vec3 v) {
  return mix(v * 12.92, 1.055 * pow(v, vec3(1.0 / 2.4)) - 0.055, greaterThan(v, vec3(0.0031308)));
}

void main() {
  vec2 p = vec2(gl_FragCoord.x, uCanvasH - gl_FragCoord.y);
  vec2 ip = floor((p - uOffset) / uZoom);
  // Outside the image the background (the cleared canvas) shows.
  if (ip.x < 0.0 || ip.y < 0.0 || ip.x >= float(uImage.x) || ip.y >= float(uImage.y)) discard;
  ivec2 px = ivec2(floor(ip / uLevelScale)) - uTileOrigin;
  if (px.x < 0 || px.y < 0 || px.x >= uSize.x || px.y >= uSize.y) discard;
  int slot = int(texelFetch(uSlots, px, 0).r);
  vec3 c = texelFetch(uChi, ivec2(3 * uG, slot), 0).rgb;
  for (int j = 0; j < uGroups; ++j) {
    c.r += dot(texelFetch(uCoeffs, ivec3(px, j), 0), texelFetch(uChi, ivec2(j, slot), 0));
    c.g += dot(texelFetch(uCoeffs, ivec3(px, uSetStride + j), 0), texelFetch(uChi, ivec2(uG + j, slot), 0));
    c.b += dot(texelFetch(uCoeffs, ivec3(px, 2 * uSetStride + j), 0), texelFetch(uChi, ivec2(2 * uG + j, slot), 0));
  }
  vec3 v = clamp(c * uGain, 0.0, 1.0);
  if (uSrgb == 1) v = srgb(v);
  outColor = vec4(v, 1.0);
}`;

  function compile(gl, type, src) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) {
      throw new Error('shader: ' + gl.getShaderInfoLog(s));
    }
    return s;
  }

  class Renderer {
    constructor(canvas, model) {
      const gl = canvas.getContext('webgl2', {
        alpha: false,
        antialias: false,
        depth: false,
        stencil: false,
        premultipliedAlpha: false,
        preserveDrawingBuffer: true,
      });
      if (!gl) throw new Error('this browser has no WebGL2');
      this.gl = gl;
      this.model = model;
      const maxSize = gl.getParameter(gl.MAX_TEXTURE_SIZE);
      const maxLayers = gl.getParameter(gl.MAX_ARRAY_TEXTURE_LAYERS);
      if (!model.pyramid && (model.W > maxSize || model.H > maxSize)) {
        throw new Error(`the image (${model.W}×${model.H}) exceeds this GPU's texture size ${maxSize}`);
      }
      if (model.layers > maxLayers) throw new Error(`P = ${model.P} needs ${model.layers} texture layers, the GPU has ${maxLayers}`);
      if (model.slots > maxSize) throw new Error(`${model.slots} angle bins in use exceed the texture size ${maxSize}`);

      const prog = gl.createProgram();
      gl.attachShader(prog, compile(gl, gl.VERTEX_SHADER, VERTEX));
      gl.attachShader(prog, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT));
      gl.linkProgram(prog);
      if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error('program: ' + gl.getProgramInfoLog(prog));
      this.prog = prog;
      gl.useProgram(prog);
      this.u = {};
      for (const name of ['uCoeffs', 'uSlots', 'uChi', 'uGroups', 'uG', 'uSetStride', 'uImage', 'uTileOrigin', 'uSize', 'uLevelScale', 'uOffset', 'uZoom', 'uCanvasH', 'uGain', 'uSrgb']) {
        this.u[name] = gl.getUniformLocation(prog, name);
      }
      gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
      // Eigen-numbers.
      this.chi = gl.createTexture();
      gl.activeTexture(gl.TEXTURE2);
      gl.bindTexture(gl.TEXTURE_2D, this.chi);
      this.nearest(gl.TEXTURE_2D);
      gl.texStorage2D(gl.TEXTURE_2D, 1, gl.RGBA32F, model.texW, model.slots);
      gl.uniform1i(this.u.uCoeffs, 0);
      gl.uniform1i(this.u.uSlots, 1);
      gl.uniform1i(this.u.uChi, 2);
      gl.uniform1i(this.u.uG, model.G);
      gl.uniform1i(this.u.uSetStride, model.planes === 3 ? 0 : model.G);
      gl.uniform2i(this.u.uImage, model.W, model.H);
      gl.uniform1i(this.u.uSrgb, model.srgb ? 1 : 0);
      // A whole-image model is one tile of level 0.
      this.whole = model.pyramid
        ? null
        : this.makeTile({ level: 0, x0: 0, y0: 0, w: model.W, h: model.H }, model.coefficients, model.pixelSlot);
      const err = gl.getError();
      if (err !== gl.NO_ERROR) throw new Error('WebGL error ' + err + ' while uploading the model');
    }

    nearest(target) {
      const gl = this.gl;
      gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      gl.texParameteri(target, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
      gl.texParameteri(target, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    }

    // A tile's textures: its coefficients, 3G (per-channel) or G (joint
    // colour) layers of RGBA (8-bit codes or f16), and its per-pixel slots.
    makeTile(tile, coefficients, pixelSlot) {
      const gl = this.gl;
      const { w, h } = tile;
      const layers = this.model.layers;
      const u8 = coefficients instanceof Uint8Array;
      const coeffs = gl.createTexture();
      gl.activeTexture(gl.TEXTURE0);
      gl.bindTexture(gl.TEXTURE_2D_ARRAY, coeffs);
      this.nearest(gl.TEXTURE_2D_ARRAY);
      gl.texStorage3D(gl.TEXTURE_2D_ARRAY, 1, u8 ? gl.RGBA8 : gl.RGBA16F, w, h, layers);
      gl.texSubImage3D(gl.TEXTURE_2D_ARRAY, 0, 0, 0, 0, w, h, layers, gl.RGBA,
        u8 ? gl.UNSIGNED_BYTE : gl.HALF_FLOAT, coefficients);
      const slots = gl.createTexture();
      gl.activeTexture(gl.TEXTURE1);
      gl.bindTexture(gl.TEXTURE_2D, slots);
      this.nearest(gl.TEXTURE_2D);
      gl.texStorage2D(gl.TEXTURE_2D, 1, gl.R16UI, w, h);
      gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, w, h, gl.RED_INTEGER, gl.UNSIGNED_SHORT, pixelSlot);
      return { ...tile, coeffs, slots, bytes: w * h * (layers * 4 * (u8 ? 1 : 2) + 2) };
    }

    freeTile(t) {
      this.gl.deleteTexture(t.coeffs);
      this.gl.deleteTexture(t.slots);
    }

    uploadChi(data) {
      const gl = this.gl;
      gl.activeTexture(gl.TEXTURE2);
      gl.bindTexture(gl.TEXTURE_2D, this.chi);
      gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, this.model.texW, this.model.slots, gl.RGBA, gl.FLOAT, data);
    }

    // The background, then each tile (coarse levels first) as a pass of the
    // shader scissored to the tile's rectangle on the canvas.
    draw(view, K, exposure, tiles) {
      const gl = this.gl;
      const canvas = gl.canvas;
      gl.viewport(0, 0, canvas.width, canvas.height);
      gl.disable(gl.SCISSOR_TEST);
      gl.clearColor(0.086, 0.094, 0.11, 1);
      gl.clear(gl.COLOR_BUFFER_BIT);
      gl.useProgram(this.prog);
      gl.uniform1i(this.u.uGroups, Math.ceil(K / 4));
      gl.uniform2f(this.u.uOffset, view.x, view.y);
      gl.uniform1f(this.u.uZoom, view.zoom);
      gl.uniform1f(this.u.uCanvasH, canvas.height);
      gl.uniform1f(this.u.uGain, Math.pow(2, exposure));
      gl.enable(gl.SCISSOR_TEST);
      for (const t of tiles) {
        const s = Math.pow(2, t.level);
        const x0 = Math.max(0, Math.floor(view.x + t.x0 * s * view.zoom));
        const x1 = Math.min(canvas.width, Math.ceil(view.x + (t.x0 + t.w) * s * view.zoom));
        const y0 = Math.max(0, Math.floor(view.y + t.y0 * s * view.zoom));
        const y1 = Math.min(canvas.height, Math.ceil(view.y + (t.y0 + t.h) * s * view.zoom));
        if (x1 <= x0 || y1 <= y0) continue;
        gl.scissor(x0, canvas.height - y1, x1 - x0, y1 - y0);
        gl.activeTexture(gl.TEXTURE0);
        gl.bindTexture(gl.TEXTURE_2D_ARRAY, t.coeffs);
        gl.activeTexture(gl.TEXTURE1);
        gl.bindTexture(gl.TEXTURE_2D, t.slots);
        gl.uniform2i(this.u.uTileOrigin, t.x0, t.y0);
        gl.uniform2i(this.u.uSize, t.w, t.h);
        gl.uniform1f(this.u.uLevelScale, s);
        gl.drawArrays(gl.TRIANGLES, 0, 3);
      }
      gl.disable(gl.SCISSOR_TEST);
    }
  }

  // ---------------------------------------------------------------- loading

  async function fetchBytes(base, name) {
    const r = await fetch(new URL(name, base));
    if (!r.ok) throw new Error(`${name}: HTTP ${r.status}`);
    return r.arrayBuffer();
  }

  // libwebp's luma to red of a neutral-chroma pixel (VP8YUVToR with
  // v = 128), as browsers decode a lossy WebP: a coded plane's code c is
  // stored as luma 16 + c, so the page inverts this table on the red channel.
  const LUMA_TO_RED = (() => {
    const t = new Uint8Array(256);
    for (let y = 0; y < 256; y++) {
      const r = ((y * 19077) >> 8) + ((128 * 26149) >> 8) - 14234;
      t[y] = Math.max(0, Math.min(255, r >> 6));
    }
    return t;
  })();

  // Red to code: the inverse of LUMA_TO_RED on the codes' lumas; a red no
  // luma gives goes to the nearest code's (luma past the range clamps, as
  // the CLI's decoder clamps it).
  function redToCode(levels, lumaOffset) {
    const reds = [];
    for (let c = 0; c < levels; c++) reds.push(LUMA_TO_RED[c + lumaOffset]);
    const t = new Uint8Array(256);
    for (let r = 0; r < 256; r++) {
      let best = 0;
      for (let c = 1; c < levels; c++) if (Math.abs(reds[c] - r) < Math.abs(reds[best] - r)) best = c;
      t[r] = best;
    }
    return t;
  }

  // The RGBA pixels of an image file as decoded, without colour management
  // (no profile or gamma conversion, no premultiplied alpha).
  async function decodePixels(buf, type, name, w, h) {
    let bmp;
    try {
      bmp = await createImageBitmap(new Blob([buf], { type }), {
        colorSpaceConversion: 'none',
        premultiplyAlpha: 'none',
      });
    } catch (e) {
      throw new Error(`${name}: this browser cannot decode it (${e && e.message ? e.message : e})`);
    }
    if (bmp.width !== w || bmp.height !== h) {
      throw new Error(`${name}: a ${bmp.width}×${bmp.height} image where ${w}×${h} is expected`);
    }
    const canvas = typeof OffscreenCanvas !== 'undefined'
      ? new OffscreenCanvas(w, h)
      : Object.assign(document.createElement('canvas'), { width: w, height: h });
    const ctx = canvas.getContext('2d', { willReadFrequently: true, alpha: false });
    ctx.drawImage(bmp, 0, 0);
    bmp.close();
    return ctx.getImageData(0, 0, w, h).data;
  }

  // A coded model's plane images as 8-bit code layers, laid out as an 8-bit
  // coefficients.bin: plane s·P + k goes to layer s·G + ⌊k/4⌋, channel k mod 4.
  async function decodePlanes(base, c, W, H, P, G, layers) {
    const inv = redToCode(c.code_levels, c.luma_offset);
    const codes = new Uint8Array(layers * W * H * 4);
    const tiles = c.tiles;
    if (c.images.length !== c.planes * tiles.length) {
      throw new Error(`model.json: ${c.images.length} images for ${c.planes} planes of ${tiles.length} tiles`);
    }
    await Promise.all(c.images.map(async (name, n) => {
      const plane = Math.floor(n / tiles.length);
      const [x0, y0, tw, th] = tiles[n % tiles.length];
      const set = Math.floor(plane / P);
      const k = plane % P;
      const px = await decodePixels(await fetchBytes(base, name), 'image/webp', name, tw, th);
      const layer = (set * G + (k >> 2)) * W * H;
      for (let y = 0; y < th; y++) {
        for (let x = 0; x < tw; x++) {
          codes[(layer + (y0 + y) * W + x0 + x) * 4 + (k & 3)] = inv[px[(y * tw + x) * 4]];
        }
      }
    }));
    return codes;
  }

  // Tile (col, row) of pyramid level `level`: its codes laid out as a
  // whole-image model's layers (plane s·P + k to layer s·G + ⌊k/4⌋,
  // channel k mod 4) and its slots, with its place in the level.
  async function loadTile(model, level, col, row) {
    const p = model.pyramid;
    const [lw, lh] = p.levels[level];
    const x0 = col * p.tile;
    const y0 = row * p.tile;
    const w = Math.min(p.tile, lw - x0);
    const h = Math.min(p.tile, lh - y0);
    const name = (pattern, plane) => pattern
      .replace('{level}', level).replace('{col}', col).replace('{row}', row).replace('{plane}', plane);
    const n = w * h;
    const codes = new Uint8Array(model.layers * n * 4);
    const slotName = name(p.slotsPattern, 0);
    const slotPixels = fetchBytes(p.base, slotName).then((buf) => decodePixels(buf, 'image/png', slotName, w, h));
    await Promise.all(Array.from({ length: p.planes }, async (_, plane) => {
      const file = name(p.pattern, plane);
      const px = await decodePixels(await fetchBytes(p.base, file), 'image/webp', file, w, h);
      const k = plane % model.P;
      const at = (Math.floor(plane / model.P) * model.G + (k >> 2)) * n;
      for (let i = 0; i < n; i++) codes[(at + i) * 4 + (k & 3)] = p.inv[px[i * 4]];
    }));
    const spx = await slotPixels;
    const slots = new Uint16Array(n);
    for (let i = 0; i < n; i++) slots[i] = p.slotOf[p.wide ? spx[4 * i] * 256 + spx[4 * i + 1] : spx[4 * i]] || 0;
    return { tile: { level, col, row, x0, y0, w, h }, codes, slots };
  }

  // The tiles of `level` that cover the canvas rectangle of `view`.
  function tilesInView(model, level, view, cw, ch) {
    const p = model.pyramid;
    const s = Math.pow(2, level);
    const [lw, lh] = p.levels[level];
    const cols = Math.ceil(lw / p.tile);
    const rows = Math.ceil(lh / p.tile);
    const span = (offset, size, n) => {
      const lo = Math.floor(-offset / view.zoom / s / p.tile);
      const hi = Math.floor(((size - offset) / view.zoom / s - 1e-6) / p.tile);
      return [Math.max(0, lo), Math.min(n - 1, hi)];
    };
    const [c0, c1] = span(view.x, cw, cols);
    const [r0, r1] = span(view.y, ch, rows);
    const out = [];
    for (let r = r0; r <= r1; r++) for (let c = c0; c <= c1; c++) out.push([level, c, r]);
    return out;
  }

  async function loadModel() {
    const base = new URL('.', location.href);
    const r = await fetch(new URL('model.json', base));
    if (!r.ok) throw new Error(`model.json: HTTP ${r.status}`);
    const j = await r.json();
    if (j.format !== 'eigenlight-web' || j.format_version !== 1) {
      throw new Error('model.json is not an eigenlight-web (version 1) description');
    }
    const f = j.files;
    const coded = f.coefficients.dtype === 'webp';
    const tiled = f.coefficients.dtype === 'webp-pyramid';
    const [rotBuf, coefBuf, binBuf] = await Promise.all([
      fetchBytes(base, f.rotated.name),
      coded || tiled ? null : fetchBytes(base, f.coefficients.name),
      tiled ? null : fetchBytes(base, f.bins.name),
    ]);
    const W = j.width;
    const H = j.height;
    const P = j.components;
    const N = j.cells;
    const G = f.coefficients.groups;
    const slots = j.bins_used.length;
    // Exports from before joint colour models say nothing: per-channel.
    const color = j.color_basis || 'per-channel';
    if (color !== 'per-channel' && color !== 'joint') throw new Error(`model.json: unknown color_basis ${color}`);
    const planes = color === 'joint' ? 3 : 1;
    const layers = color === 'joint' ? G : 3 * G;
    const check = (name, got, want) => {
      if (got !== want) throw new Error(`${name}: ${got} bytes, expected ${want}`);
    };
    let rotated;
    if (f.rotated.dtype === 'u8-rows') {
      // 8-bit bases: per slot P rows of codes (value = offset + code·scale,
      // per slot and component), then the mean row in f16.
      const row = planes * N;
      const per = P * row + 2 * row;
      check(f.rotated.name, rotBuf.byteLength, slots * per);
      const codes = new Uint8Array(rotBuf);
      const off = f.rotated.row_offset;
      const sc = f.rotated.row_scale;
      rotated = new Float32Array(slots * (P + 1) * row);
      for (let s = 0; s < slots; s++) {
        for (let k = 0; k < P; k++) {
          const o = Math.fround(off[s * P + k]);
          const c = Math.fround(sc[s * P + k]);
          const from = s * per + k * row;
          const to = (s * (P + 1) + k) * row;
          // f32 arithmetic as the CLI's: round the product, then the sum.
          for (let i = 0; i < row; i++) rotated[to + i] = Math.fround(o + Math.fround(codes[from + i] * c));
        }
        const mean = halfToFloat(new Uint16Array(rotBuf.slice(s * per + P * row, (s + 1) * per)));
        rotated.set(mean, (s * (P + 1) + P) * row);
      }
    } else {
      const rb = f.rotated.dtype === 'f16' ? 2 : 4;
      check(f.rotated.name, rotBuf.byteLength, slots * (P + 1) * planes * N * rb);
      rotated = rb === 2 ? halfToFloat(new Uint16Array(rotBuf)) : new Float32Array(rotBuf);
    }
    const u8 = coded || tiled || f.coefficients.dtype === 'u8';
    let coefficients = null;
    if (tiled) {
      // Fetched tile by tile as the view needs them (loadTile).
    } else if (coded) {
      coefficients = await decodePlanes(base, f.coefficients, W, H, P, G, layers);
    } else {
      check(f.coefficients.name, coefBuf.byteLength, layers * W * H * 4 * (u8 ? 1 : 2));
      coefficients = u8 ? new Uint8Array(coefBuf) : new Uint16Array(coefBuf);
    }
    let bins = null;
    if (tiled) {
      // Each tile's slots come with it.
    } else if (f.bins.dtype === 'png-grey8' || f.bins.dtype === 'png-rgb16') {
      // A coded model's slot map: grey (value = R) or RGB (value = 256·R + G).
      const px = await decodePixels(binBuf, 'image/png', f.bins.name, W, H);
      const wide = f.bins.dtype === 'png-rgb16';
      bins = new Uint16Array(W * H);
      for (let i = 0; i < W * H; i++) bins[i] = wide ? px[4 * i] * 256 + px[4 * i + 1] : px[4 * i];
    } else {
      check(f.bins.name, binBuf.byteLength, W * H * 2);
      bins = new Uint16Array(binBuf);
    }
    const slotOf = new Int32Array(j.angle_bins).fill(0);
    j.bins_used.forEach((b, s) => {
      slotOf[b] = s;
    });
    let pixelSlot = null;
    if (bins) {
      pixelSlot = new Uint16Array(W * H);
      for (let i = 0; i < W * H; i++) pixelSlot[i] = slotOf[bins[i]] || 0;
    }
    let pyramid = null;
    if (tiled) {
      const c = f.coefficients;
      if (!Array.isArray(c.levels) || !c.levels.length || !(c.tile > 0)) throw new Error('model.json: a tile pyramid without levels');
      if (c.levels[0][0] !== W || c.levels[0][1] !== H) throw new Error(`model.json: level 0 is ${c.levels[0]}, the image ${W}×${H}`);
      pyramid = {
        base,
        tile: c.tile,
        levels: c.levels,
        planes: c.planes,
        pattern: c.pattern,
        slotsPattern: f.bins.pattern,
        wide: f.bins.dtype === 'png-rgb16',
        inv: redToCode(c.code_levels, c.luma_offset),
        slotOf,
      };
    }
    const grid = new Grid(j.grid.q, j.grid.projection, j.grid.rows, j.grid.cols);
    if (grid.n !== N) throw new Error(`the grid has ${grid.n} cells, model.json says ${N}`);
    const skies = j.skies.map((s) => ({ ...s, sky: Float64Array.from(s.sky) }));
    return {
      json: j,
      W, H, P, N, G, slots, planes, layers,
      texW: 3 * G + 1,
      rotated,
      coefficients,
      pixelSlot,
      pyramid,
      grid,
      skies,
      scale: u8 ? f.coefficients.scale : null,
      offset: u8 ? f.coefficients.offset : null,
      slotCluster: coded || tiled ? Int32Array.from(j.slot_cluster) : null,
      srgb: j.input_encoding === 'srgb',
    };
  }

  // ---------------------------------------------------------------- self test

  // ?selftest=interp&dirs=x,y,z;…[&grid=model|Q,projection|…]: the
  // directional-light weights of every direction on every grid, as JSON.
  function runSelftest(modelGrid) {
    const out = $('selftest');
    const specs = (params.get('grid') || 'model').split('|');
    const grids = specs.map((spec) => {
      if (spec === 'model') {
        if (!modelGrid) throw new Error('selftest: no model grid');
        return modelGrid;
      }
      const [q, projection] = spec.split(',');
      return Grid.build(parseInt(q, 10), projection || 'equidistant');
    });
    const dirs = (params.get('dirs') || '')
      .split(';')
      .filter((s) => s.length)
      .map((s) => s.split(',').map(Number));
    const result = grids.map((g) => ({
      q: g.q,
      projection: g.projection,
      cells: g.n,
      weights: dirs.map((d) => g.interpolate(d)),
    }));
    out.textContent = JSON.stringify(result);
    out.hidden = false;
    document.title = 'ready';
    report('selftest', out.textContent);
  }

  // ?selftest=codes: FNV-1a (32-bit) hashes of the 8-bit coefficient
  // layers as the page holds them and of the per-pixel slots (u16,
  // little-endian), as JSON: a coded model's decoded planes are checked
  // against the CLI's codes this way.
  function fnv1a(bytes) {
    let h = 0x811c9dc5;
    for (let i = 0; i < bytes.length; i++) h = Math.imul(h ^ bytes[i], 0x01000193);
    return h >>> 0;
  }

  // A pyramid's level 0, tile by tile, as a whole-image model's layers.
  async function wholeLevel0(model) {
    const { W, H, layers } = model;
    const codes = new Uint8Array(layers * W * H * 4);
    const slots = new Uint16Array(W * H);
    const keys = tilesInView(model, 0, { x: 0, y: 0, zoom: 1 }, W, H);
    for (const [, col, row] of keys) {
      const t = await loadTile(model, 0, col, row);
      const { x0, y0, w, h } = t.tile;
      for (let l = 0; l < layers; l++) {
        for (let y = 0; y < h; y++) {
          const from = ((l * h + y) * w) * 4;
          codes.set(t.codes.subarray(from, from + w * 4), ((l * H + y0 + y) * W + x0) * 4);
        }
      }
      for (let y = 0; y < h; y++) slots.set(t.slots.subarray(y * w, (y + 1) * w), (y0 + y) * W + x0);
    }
    return { codes, slots };
  }

  async function runCodesSelftest(model) {
    const out = $('selftest');
    if (model.pyramid) {
      const whole = await wholeLevel0(model);
      model = { ...model, coefficients: whole.codes, pixelSlot: whole.slots };
    }
    const c = model.coefficients;
    const slots = new Uint8Array(model.pixelSlot.length * 2);
    model.pixelSlot.forEach((v, i) => {
      slots[2 * i] = v & 255;
      slots[2 * i + 1] = v >> 8;
    });
    out.textContent = JSON.stringify({
      codes: c instanceof Uint8Array ? fnv1a(c) : null,
      length: c.length,
      slots: fnv1a(slots),
      luma_to_red: Array.from(LUMA_TO_RED),
    });
    out.hidden = false;
    document.title = 'ready';
    report('selftest', out.textContent);
  }

  // The canvas as drawn (its buffer is preserved), top row first: "W H HEX",
  // HEX the RGB bytes.
  function framePixels(gl) {
    const w = gl.drawingBufferWidth;
    const h = gl.drawingBufferHeight;
    const rgba = new Uint8Array(w * h * 4);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, rgba);
    const hex = new Array(w * h * 3);
    for (let y = 0; y < h; y++) {
      const row = (h - 1 - y) * w * 4;
      for (let x = 0; x < w; x++) {
        for (let c = 0; c < 3; c++) {
          hex[(y * w + x) * 3 + c] = rgba[row + x * 4 + c].toString(16).padStart(2, '0');
        }
      }
    }
    return `${w} ${h} ${hex.join('')}`;
  }

  // ---------------------------------------------------------------- the app

  function parseNumber(name, fallback) {
    const v = params.get(name);
    if (v === null || v === '') return fallback;
    const x = Number(v);
    if (!Number.isFinite(x)) throw new Error(`?${name}=${v} is not a number`);
    return x;
  }

  function fail(e) {
    const msg = e && e.message ? e.message : String(e);
    const st = $('status');
    st.textContent = 'error: ' + msg;
    st.classList.add('error');
    const out = $('selftest');
    out.textContent = 'error: ' + msg;
    out.hidden = false;
    document.title = 'error';
    report('error', msg.replace(/\s+/g, ' '));
    console.error(e);
  }

  async function main() {
    if (testMode) document.body.classList.add('test');
    const needsModel = !selftest || (params.get('grid') || 'model').split('|').includes('model');
    if (selftest === 'interp' && !needsModel) {
      runSelftest(null);
      return;
    }
    const model = await loadModel();
    if (selftest === 'interp') {
      runSelftest(model.grid);
      return;
    }
    if (selftest === 'codes') {
      await runCodesSelftest(model);
      return;
    }
    const j = model.json;
    const canvas = $('image');
    const renderer = new Renderer(canvas, model);
    const grid = model.grid;

    // State.
    const lightParam = params.get('light');
    const skyParam = params.get('sky');
    const state = {
      lightOn: lightParam !== 'none' && !(skyParam && lightParam === null),
      light: normalise(j.default_light),
      intensity: parseNumber('intensity', 1),
      sky: null,
      rotate: parseNumber('rotate', 0),
      exposure: 0,
      K: model.P,
    };
    if (lightParam && lightParam !== 'none') {
      const v = lightParam.split(',').map(Number);
      if (v.length !== 3 || !v.every(Number.isFinite) || Math.hypot(v[0], v[1], v[2]) < 1e-9) {
        throw new Error(`?light=${lightParam}: give x,y,z`);
      }
      state.light = normalise(v);
    }
    if (skyParam) {
      state.sky = model.skies.find((s) => s.name === skyParam) || null;
      if (!state.sky) throw new Error(`?sky=${skyParam}: this export has ${model.skies.map((s) => s.name).join(', ') || 'no skies'}`);
      state.exposure = state.sky.exposure_ev;
    }
    state.exposure = parseNumber('exposure', state.exposure);
    state.K = Math.max(1, Math.min(model.P, Math.round(parseNumber('k', model.P))));

    // View (canvas pixels): image top-left at (x, y), zoom canvas px per image px.
    const view = { x: 0, y: 0, zoom: 1 };
    const dpr = testMode ? 1 : window.devicePixelRatio || 1;
    // ?zoom= of the test mode: the canvas is the image at that zoom.
    const testZoom = testMode ? parseNumber('zoom', 1) : 1;
    if (!(testZoom > 0 && testZoom <= 64)) throw new Error(`?zoom=${params.get('zoom')}: give a zoom in (0, 64]`);
    function resize() {
      if (testMode) {
        canvas.width = Math.ceil(model.W * testZoom);
        canvas.height = Math.ceil(model.H * testZoom);
        canvas.style.width = canvas.width / (window.devicePixelRatio || 1) + 'px';
        canvas.style.height = canvas.height / (window.devicePixelRatio || 1) + 'px';
        return;
      }
      const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
      const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
      if (canvas.width !== w || canvas.height !== h) {
        canvas.width = w;
        canvas.height = h;
      }
    }
    function fit() {
      resize();
      const z = Math.min(canvas.width / model.W, canvas.height / model.H) * 0.96;
      view.zoom = z >= 1 ? Math.floor(z * 4) / 4 : z;
      view.x = (canvas.width - model.W * view.zoom) / 2;
      view.y = (canvas.height - model.H * view.zoom) / 2;
    }
    function oneToOne() {
      resize();
      view.zoom = 1;
      view.x = Math.round((canvas.width - model.W) / 2);
      view.y = Math.round((canvas.height - model.H) / 2);
    }

    // Eigen-numbers, cached per light source.
    let envRaw = null;
    let dirRaw = null;
    const chiData = new Float32Array(model.slots * model.texW * 4);
    let chiDirty = true;
    let chiMs = 0;

    function envChi() {
      if (envRaw) return envRaw;
      const t = performance.now();
      const map = state.sky ? skyLightMap(grid, state.sky, (state.rotate * Math.PI) / 180) : new Float64Array(model.N * 3);
      envRaw = rawChi(model, map);
      chiMs += performance.now() - t;
      return envRaw;
    }
    function dirChi() {
      if (dirRaw) return dirRaw;
      const t = performance.now();
      const map = new Float64Array(model.N * 3);
      if (state.lightOn) {
        const I = state.intensity;
        addDirectional(map, grid, state.light, [I, I, I]);
      }
      dirRaw = rawChi(model, map);
      chiMs += performance.now() - t;
      return dirRaw;
    }

    // Tiles of a pyramid: the loaded ones by key "level/col/row" (with the
    // frame they were last drawn in), the ones loading, and the GPU memory
    // they may hold (the tiles in view are kept whatever it is).
    const tiles = new Map();
    const loading = new Set();
    const TILE_BUDGET = 512 * 1024 * 1024;
    const MAX_LOADING = 6;
    let frameNo = 0;
    let tileError = null;
    const key = (t) => t.join('/');
    // The coarsest level whose pixels are at most 1.19 canvas pixels
    // (2^level · zoom ≤ 2^¼): a fitted view of a big image fetches the
    // level about its size, not one two or four times as large.
    function viewLevel() {
      const top = model.pyramid.levels.length - 1;
      return Math.max(0, Math.min(top, Math.floor(Math.log2(1 / view.zoom) + 0.25 + 1e-9)));
    }
    function requestTiles(wanted) {
      for (const t of wanted) {
        if (loading.size >= MAX_LOADING) break;
        const k = key(t);
        if (tiles.has(k) || loading.has(k)) continue;
        loading.add(k);
        loadTile(model, t[0], t[1], t[2]).then((d) => {
          loading.delete(k);
          tiles.set(k, { ...renderer.makeTile(d.tile, d.codes, d.slots), used: frameNo });
          requestRender();
        }).catch((e) => {
          loading.delete(k);
          tileError = e;
          requestRender();
        });
      }
    }
    // What to draw: the tiles in view at the view's level when all are
    // loaded, else every loaded tile in view from the top level down; the
    // loads to start (the top level first); least recently drawn tiles past
    // the budget freed.
    function tilesToDraw() {
      if (!model.pyramid) return { draw: [renderer.whole], complete: true };
      const level = viewLevel();
      const top = model.pyramid.levels.length - 1;
      const cw = canvas.width;
      const ch = canvas.height;
      const need = tilesInView(model, level, view, cw, ch);
      const complete = need.every((t) => tiles.has(key(t)));
      const wanted = [];
      if (!complete) {
        for (const t of tilesInView(model, top, view, cw, ch)) wanted.push(t);
        wanted.push(...need);
      }
      requestTiles(wanted);
      const levels = complete ? [level] : Array.from({ length: top - level + 1 }, (_, i) => top - i);
      const draw = [];
      frameNo++;
      for (const l of levels) {
        for (const t of tilesInView(model, l, view, cw, ch)) {
          const got = tiles.get(key(t));
          if (got) {
            got.used = frameNo;
            draw.push(got);
          }
        }
      }
      let bytes = 0;
      for (const t of tiles.values()) bytes += t.bytes;
      if (bytes > TILE_BUDGET) {
        const old = [...tiles.entries()].filter(([, t]) => t.used < frameNo).sort((a, b) => a[1].used - b[1].used);
        for (const [k, t] of old) {
          if (bytes <= TILE_BUDGET) break;
          renderer.freeTile(t);
          tiles.delete(k);
          bytes -= t.bytes;
        }
      }
      return { draw, complete };
    }

    let pending = false;
    let firstFrame = true;
    function requestRender() {
      if (!pending) {
        pending = true;
        requestAnimationFrame(frame);
      }
    }
    // χ (where the light changed), the χ upload and the per-pixel sum; the
    // times of the whole, of χ and of the GPU sum (gl.finish waits for it).
    function renderNow(sync) {
      resize();
      const t0 = performance.now();
      chiMs = 0;
      if (chiDirty) {
        const raws = [envChi(), dirChi()];
        const t = performance.now();
        chiTexture(model, raws, state.K, chiData);
        renderer.uploadChi(chiData);
        chiMs += performance.now() - t;
        chiDirty = false;
      }
      const t1 = performance.now();
      const { draw, complete } = tilesToDraw();
      viewComplete = complete;
      // While a pyramid's tiles load, a partial view is drawn at most every
      // PARTIAL_MS (none in the test mode): each tile's arrival would redraw
      // the view, work that a slow GPU does instead of decoding the rest.
      if (!complete) {
        if (testMode || t1 - lastPartial < PARTIAL_MS) {
          if (!testMode && !partialTimer) {
            partialTimer = setTimeout(() => {
              partialTimer = null;
              requestRender();
            }, PARTIAL_MS);
          }
          return [performance.now() - t0, chiMs, 0];
        }
        lastPartial = t1;
      }
      renderer.draw(view, state.K, state.exposure, draw);
      renderer.gl.finish();
      // gl.finish may return before a software renderer (SwiftShader) has
      // drawn; reading a pixel back waits for it. Done for the timed
      // frames (the first complete view, ?bench), not for every frame: a
      // pyramid's partial frames then overlap the tiles' decoding.
      if (sync && complete) renderer.gl.readPixels(0, 0, 1, 1, renderer.gl.RGBA, renderer.gl.UNSIGNED_BYTE, onePixel);
      const t2 = performance.now();
      return [t2 - t0, chiMs, t2 - t1];
    }
    let viewComplete = false;
    const PARTIAL_MS = 250;
    let lastPartial = -Infinity;
    let partialTimer = null;
    const onePixel = new Uint8Array(4);
    const timing = (label, t) =>
      `${label} ${t[0].toFixed(1)} ms (χ ${t[1].toFixed(1)} ms, GPU sum ${t[2].toFixed(1)} ms)`;
    function frame() {
      pending = false;
      if (tileError) {
        fail(tileError);
        return;
      }
      let t = renderNow(firstFrame);
      // The test mode's first frame is the complete view.
      if (testMode && !viewComplete) return;
      let label = 'frame';
      const bench = firstFrame && viewComplete ? Math.min(1000, Math.round(parseNumber('bench', 0))) : 0;
      if (bench > 0) {
        // ?bench=N: N more frames, each with χ recomputed from scratch; show
        // the median (the first, cold frame left out).
        const runs = [];
        for (let i = 0; i < bench; i++) {
          envRaw = null;
          dirRaw = null;
          chiDirty = true;
          runs.push(renderNow(true));
        }
        const med = (i) => runs.map((r) => r[i]).sort((x, y) => x - y)[runs.length >> 1];
        t = [med(0), med(1), med(2)];
        label = `median of ${bench} frames:`;
        if (!testMode) report('bench', `${t[0].toFixed(1)} ${t[1].toFixed(1)} ${t[2].toFixed(1)}`);
      }
      if (!testMode) {
        $('timing').textContent = timing(label, t);
        drawHemisphere();
        updateTexts();
      }
      if (firstFrame && viewComplete) {
        firstFrame = false;
        $('status').textContent = '';
        if (!testMode) report('view', performance.now().toFixed(0));
        if (testMode) {
          document.title = 'ready';
          report('frame', framePixels(renderer.gl));
        }
        document.body.dataset.ready = '1';
      }
    }
    function lightChanged() {
      dirRaw = null;
      chiDirty = true;
      requestRender();
    }
    function envChanged() {
      envRaw = null;
      chiDirty = true;
      requestRender();
    }

    if (testMode) {
      resize();
      view.x = 0;
      view.y = 0;
      view.zoom = testZoom;
      requestRender();
      return;
    }

    // ------------------------------------------------ controls

    const fmt = (v, d) => (Math.abs(v) < 0.5 * Math.pow(10, -d) ? 0 : v).toFixed(d);
    const name = j.model_name || 'MODEL';
    $('info').textContent = `${name} · ${model.W}×${model.H} · P = ${model.P}${model.planes === 3 ? ' (joint colour)' : ''} · N = ${model.N} cells (Q = ${j.q}, ${j.projection}) · ${j.alignment}${j.alignment !== 'none' ? `, ${model.slots} of ${j.angle_bins} bins` : ''} · ${j.quantization}${model.pyramid ? ` · ${model.pyramid.levels.length} levels of ${model.pyramid.tile}-px tiles` : ''}`;
    document.title = `${name} · eigenlight viewer`;

    const kIn = $('k');
    kIn.max = String(model.P);
    kIn.value = String(state.K);
    const expIn = $('exposure');
    expIn.value = String(state.exposure);
    const rotIn = $('rotate');
    rotIn.value = String(state.rotate);
    // The intensity slider is in stops (log2), so a light can match a sky.
    const intIn = $('intensity');
    intIn.value = String(state.intensity > 0 ? Math.log2(state.intensity) : Number(intIn.min));
    const onIn = $('light-on');
    onIn.checked = state.lightOn;
    const skyIn = $('sky');
    for (const s of model.skies) {
      const o = document.createElement('option');
      o.value = s.name;
      o.textContent = `${s.name} (sun ${s.sun_elevation_deg}°, azimuth ${s.sun_azimuth_deg}°)`;
      skyIn.appendChild(o);
    }
    skyIn.value = state.sky ? state.sky.name : '';

    function updateTexts() {
      $('k-out').textContent = String(state.K);
      $('exposure-out').textContent = `${fmt(state.exposure, 1)} EV`;
      $('rotate-out').textContent = `${fmt(state.rotate, 0)}°`;
      const I = state.intensity;
      $('intensity-out').textContent = I >= 100 ? I.toExponential(1) : I >= 10 ? I.toFixed(1) : I.toFixed(2);
      const L = state.light;
      $('light-vec').textContent = state.lightOn ? `light ${fmt(L[0], 3)}, ${fmt(L[1], 3)}, ${fmt(L[2], 3)}` : 'light off';
      $('zoom-out').textContent = `zoom ${(view.zoom / dpr).toFixed(2)}×`;
      // The command that gives the same picture (the CLI turns --light with
      // --env-rotate, so the light is given turned back).
      const parts = [`eigenlight relight ${name}`];
      const rad = (state.rotate * Math.PI) / 180;
      if (state.sky) {
        const s = state.sky;
        parts.push(`--sky --sun-elevation ${s.sun_elevation_deg} --sun-azimuth ${s.sun_azimuth_deg} --turbidity ${s.turbidity}`);
        if (state.rotate !== 0) parts.push(`--env-rotate ${fmt(state.rotate, 0)}`);
      }
      if (state.lightOn) {
        const l = state.sky ? rotateZ(state.light, -rad) : state.light;
        parts.push(`--light ${fmt(l[0], 4)},${fmt(l[1], 4)},${fmt(l[2], 4)}`);
        if (state.intensity !== 1) parts.push(`--light-color ${Number(state.intensity.toPrecision(4))}`);
      }
      parts.push(`--exposure ${fmt(state.exposure, 1)}`);
      if (state.K !== model.P) parts.push(`-k ${state.K}`);
      parts.push('-o out.png');
      $('cli').textContent = parts.join(' ');
    }

    kIn.addEventListener('input', () => {
      state.K = parseInt(kIn.value, 10);
      chiDirty = true;
      requestRender();
    });
    expIn.addEventListener('input', () => {
      state.exposure = parseFloat(expIn.value);
      requestRender();
    });
    rotIn.addEventListener('input', () => {
      state.rotate = parseFloat(rotIn.value);
      envChanged();
    });
    intIn.addEventListener('input', () => {
      const stops = parseFloat(intIn.value);
      state.intensity = stops <= Number(intIn.min) ? 0 : Math.pow(2, stops);
      lightChanged();
    });
    onIn.addEventListener('change', () => {
      state.lightOn = onIn.checked;
      lightChanged();
    });
    skyIn.addEventListener('change', () => {
      state.sky = model.skies.find((s) => s.name === skyIn.value) || null;
      state.exposure = state.sky ? state.sky.exposure_ev : 0;
      expIn.value = String(state.exposure);
      envChanged();
    });
    $('fit').addEventListener('click', () => {
      fit();
      requestRender();
    });
    $('one').addEventListener('click', () => {
      oneToOne();
      requestRender();
    });

    // Pan (drag) and zoom (wheel) on the image.
    let drag = null;
    canvas.addEventListener('pointerdown', (e) => {
      drag = { x: e.clientX, y: e.clientY, vx: view.x, vy: view.y };
      canvas.setPointerCapture(e.pointerId);
      canvas.classList.add('dragging');
    });
    canvas.addEventListener('pointermove', (e) => {
      if (!drag) return;
      view.x = drag.vx + (e.clientX - drag.x) * dpr;
      view.y = drag.vy + (e.clientY - drag.y) * dpr;
      requestRender();
    });
    const endDrag = () => {
      drag = null;
      canvas.classList.remove('dragging');
    };
    canvas.addEventListener('pointerup', endDrag);
    canvas.addEventListener('pointercancel', endDrag);
    canvas.addEventListener('dblclick', () => {
      fit();
      requestRender();
    });
    canvas.addEventListener('wheel', (e) => {
      e.preventDefault();
      const r = canvas.getBoundingClientRect();
      const cx = (e.clientX - r.left) * dpr;
      const cy = (e.clientY - r.top) * dpr;
      const step = e.deltaMode === 1 ? e.deltaY * 16 : e.deltaY;
      const z = Math.min(64, Math.max(0.05, view.zoom * Math.exp(-step * 0.0015)));
      view.x = cx - ((cx - view.x) * z) / view.zoom;
      view.y = cy - ((cy - view.y) * z) / view.zoom;
      view.zoom = z;
      requestRender();
    }, { passive: false });
    window.addEventListener('resize', requestRender);

    // The hemisphere widget: orthographic view from above, +x right, +y up.
    const hemi = $('hemisphere');
    const hctx = hemi.getContext('2d');
    const hdpr = window.devicePixelRatio || 1;
    const HS = 230;
    hemi.width = HS * hdpr;
    hemi.height = HS * hdpr;
    const HC = HS / 2;
    const HR = 98;
    function drawHemisphere() {
      const c = hctx;
      c.setTransform(hdpr, 0, 0, hdpr, 0, 0);
      c.clearRect(0, 0, HS, HS);
      const g = c.createRadialGradient(HC, HC, 0, HC, HC, HR);
      g.addColorStop(0, '#2b3039');
      g.addColorStop(1, '#15171b');
      c.fillStyle = g;
      c.beginPath();
      c.arc(HC, HC, HR, 0, 2 * Math.PI);
      c.fill();
      c.strokeStyle = '#3a3f48';
      c.lineWidth = 1;
      for (const el of [30, 60]) {
        c.beginPath();
        c.arc(HC, HC, HR * Math.cos((el * Math.PI) / 180), 0, 2 * Math.PI);
        c.stroke();
      }
      c.beginPath();
      c.moveTo(HC - HR, HC);
      c.lineTo(HC + HR, HC);
      c.moveTo(HC, HC - HR);
      c.lineTo(HC, HC + HR);
      c.stroke();
      c.strokeStyle = '#59606b';
      c.beginPath();
      c.arc(HC, HC, HR, 0, 2 * Math.PI);
      c.stroke();
      // Cell centres (the input lights of a grid dataset), brighter if covered.
      const covered = j.grid.covered || [];
      const weights = new Map(state.lightOn ? grid.interpolate(state.light) : []);
      for (let i = 0; i < grid.n; i++) {
        const x = HC + grid.dirs[3 * i] * HR;
        const y = HC - grid.dirs[3 * i + 1] * HR;
        const w = weights.get(i);
        c.fillStyle = w ? '#f2b441' : covered[i] ? '#6d7480' : '#3d424b';
        c.beginPath();
        c.arc(x, y, w ? 1.5 + 3 * w : 1.3, 0, 2 * Math.PI);
        c.fill();
      }
      if (state.sky && state.sky.sun_rgb.some((v) => v > 0)) {
        const s = rotateZ(state.sky.sun_direction, (state.rotate * Math.PI) / 180);
        c.fillStyle = '#ffe9a8';
        c.beginPath();
        c.arc(HC + s[0] * HR, HC - s[1] * HR, 5, 0, 2 * Math.PI);
        c.fill();
        c.fillStyle = '#8a909a';
        c.font = '10px system-ui, sans-serif';
        const lx = Math.min(HS - 18, HC + s[0] * HR + 7);
        c.fillText('sun', lx, HC - s[1] * HR - 6);
      }
      c.fillStyle = '#8a909a';
      c.font = '10px system-ui, sans-serif';
      c.fillText('+x', HC + HR + 3, HC + 3);
      c.fillText('+y', HC - 5, HC - HR - 4);
      if (state.lightOn) {
        const x = HC + state.light[0] * HR;
        const y = HC - state.light[1] * HR;
        c.strokeStyle = '#ffffff';
        c.lineWidth = 2;
        c.beginPath();
        c.arc(x, y, 7, 0, 2 * Math.PI);
        c.stroke();
        c.fillStyle = '#fff6d8';
        c.beginPath();
        c.arc(x, y, 3, 0, 2 * Math.PI);
        c.fill();
      }
    }
    function setLightFrom(e) {
      const r = hemi.getBoundingClientRect();
      let x = (e.clientX - r.left - (HC * r.width) / HS) / ((HR * r.width) / HS);
      let y = -(e.clientY - r.top - (HC * r.height) / HS) / ((HR * r.height) / HS);
      const len = Math.hypot(x, y);
      const max = 0.999;
      if (len > max) {
        x = (x / len) * max;
        y = (y / len) * max;
      }
      state.light = [x, y, Math.sqrt(Math.max(0, 1 - x * x - y * y))];
      if (!state.lightOn) {
        state.lightOn = true;
        onIn.checked = true;
      }
      lightChanged();
    }
    let hemiDrag = false;
    hemi.addEventListener('pointerdown', (e) => {
      hemiDrag = true;
      hemi.setPointerCapture(e.pointerId);
      setLightFrom(e);
    });
    hemi.addEventListener('pointermove', (e) => {
      if (hemiDrag) setLightFrom(e);
    });
    hemi.addEventListener('pointerup', () => {
      hemiDrag = false;
    });
    hemi.addEventListener('pointercancel', () => {
      hemiDrag = false;
    });

    fit();
    requestRender();
  }

  main().catch(fail);
})();
