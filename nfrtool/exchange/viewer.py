"""``nfrtool view``: a self-contained HTML page to look at a .glb (blendshapes, animation).

The page holds everything it needs — three.js (vendored under ``assets/vendor/three``, inlined as
``data:`` URLs in an import map) and the .glb itself (base64) — so it opens from disk in any
browser with WebGL and never touches the network. It shows the mesh (orbit with the mouse), a
slider per morph target, and play/pause + a time slider for a file with a morph-weight animation.

The URL fragment sets the state (for links and for tests): ``page.html#jawOpen=1&eyeBlinkLeft=0.5``
sets weights; ``#t=1.5`` shows the animation paused at 1.5 s; ``#play`` starts it; ``#az=30`` turns
the camera 30 degrees about the vertical; ``#probe=12,40`` puts the world positions (three.js's scene
frame: Y up, the face looking +Z, metres) of those vertices in ``document.body.dataset.probe`` (JSON):
how a test reads where a real glTF client puts the face. When the page is ready ``document.body.dataset.ready`` is ``"1"`` and
``window.nfrViewer`` holds ``names``, ``setWeight(name, w)``, ``weights()``.

Live mode (``nfrtool live``): ``#live=ws://127.0.0.1:PORT`` connects to that WebSocket. Its first
message ``{"names": [...], "ict": {ictName: index}}`` names the values; each later one
``{"seq": n, "t": ms, "w": [...]}`` sets the morph targets by name (case-insensitive; an ICT-named rig
through ``ict``), and the page answers ``{"ack": n, "lat": ms, "w": [...]}``: the influences it
applied, read back from the mesh, and the milliseconds since ``t`` (the server's wall clock at the
UDP receive). The page draws on demand (only when weights, camera, animation or size changed), so
in live mode many packets make one draw per animation frame; after each draw that showed new packets it
sends ``{"drawn": [seq...], "lat": [ms...], "next": [ms...], "render": ms}``: per packet the ms from
``t`` to that draw's ``renderer.render`` returning and to the start of the next animation frame, and
the render call's ms. Live mode draws cheaply: no antialiasing, pixel ratio 1, no preserved drawing
buffer; the sliders follow at most 10 times a second. ``window.nfrLive`` holds ``connected``,
``frames``, ``seq``, ``weights`` (the last applied, by name), ``latency`` (applied, the last 1000, ms),
``drawn`` (the last 1000, ms) and ``draws``; ``window.nfrDraw`` ``frames`` and ``ms`` (render times).
"""
from __future__ import annotations

import base64
import html
import json
from pathlib import Path

from nfrtool.core.errors import MeshError
from nfrtool.core.fs import atomic_path

THREE_VERSION = "0.160.0"
ASSETS = Path(__file__).resolve().parents[1] / "assets" / "vendor" / "three"


def _data_url(js: str) -> str:
    return "data:text/javascript;base64," + base64.b64encode(js.encode("utf-8")).decode("ascii")


def _import_map() -> dict:
    read = lambda n: (ASSETS / n).read_text(encoding="utf-8")  # noqa: E731
    loader = read("GLTFLoader.js").replace("'../utils/BufferGeometryUtils.js'", "'nfrtool/BufferGeometryUtils'")
    return {"imports": {
        "three": _data_url(read("three.module.min.js")),
        "nfrtool/BufferGeometryUtils": _data_url(read("BufferGeometryUtils.js")),
        "nfrtool/GLTFLoader": _data_url(loader),
        "nfrtool/OrbitControls": _data_url(read("OrbitControls.js")),
    }}


_PAGE = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta name="generator" content="nfrtool (three.js __THREE__)">
<title>__TITLE__ — nfrtool viewer</title>
<style>
 html, body { margin: 0; height: 100%; font: 13px/1.3 system-ui, sans-serif; background: #2b2d31; color: #ddd; }
 #app { display: flex; height: 100%; }
 #view { flex: 1; position: relative; min-width: 0; }
 #view canvas { display: block; width: 100%; height: 100%; }
 #panel { width: 270px; overflow-y: auto; background: #1f2023; padding: 8px 10px; box-sizing: border-box; }
 #panel h1 { font-size: 14px; margin: 2px 0 6px; word-break: break-all; }
 #panel .meta { color: #999; margin-bottom: 6px; }
 #anim { margin: 6px 0 10px; }
 #anim button, #reset { background: #3a3d44; color: #eee; border: 1px solid #555; border-radius: 3px; padding: 2px 10px; }
 #names { list-style: none; margin: 0; padding: 0; }
 #names li { display: grid; grid-template-columns: 1fr 90px 34px; align-items: center; gap: 4px; }
 #names .name { overflow: hidden; text-overflow: ellipsis; white-space: nowrap; }
 #names output { text-align: right; color: #aaa; font-variant-numeric: tabular-nums; }
 input[type=range] { width: 100%; }
 #error { color: #f88; white-space: pre-wrap; }
</style>
<script type="importmap">__IMPORTMAP__</script>
</head><body>
<div id="app">
 <div id="view"></div>
 <div id="panel">
  <h1 id="title">__TITLE__</h1>
  <div class="meta" id="meta"></div>
  <div class="meta" id="live" hidden></div>
  <div id="anim" hidden>
   <button id="play" type="button">play</button> <span id="clock">0.00 s</span>
   <input id="time" type="range" min="0" max="1" step="0.001" value="0" aria-label="time">
  </div>
  <button id="reset" type="button">reset weights</button>
  <ul id="names"></ul>
  <div id="error"></div>
 </div>
</div>
<script type="application/octet-stream" id="glb">__GLB__</script>
<script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'nfrtool/GLTFLoader';
import { OrbitControls } from 'nfrtool/OrbitControls';

const view = document.getElementById('view');
const fail = (e) => { document.getElementById('error').textContent = 'error: ' + e; document.body.dataset.ready = 'error'; };
try {
  const params = new URLSearchParams(location.hash.slice(1));
  const liveMode = params.has('live');
  // live mode: the cheapest draw (no MSAA, one pixel per CSS pixel, an opaque canvas the compositor takes
  // without a copy), so the main thread stays free for the messages
  const renderer = new THREE.WebGLRenderer({ antialias: !liveMode, alpha: false, preserveDrawingBuffer: !liveMode });
  renderer.setPixelRatio(liveMode ? 1 : (window.devicePixelRatio || 1));
  renderer.outputColorSpace = THREE.SRGBColorSpace;
  view.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x2b2d31);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444450, 1.6));
  const key = new THREE.DirectionalLight(0xffffff, 2.2); key.position.set(0.6, 0.8, 1.0); scene.add(key);
  const rim = new THREE.DirectionalLight(0xffffff, 0.6); rim.position.set(-1.0, 0.3, -0.8); scene.add(rim);
  const camera = new THREE.PerspectiveCamera(30, 1, 0.01, 1000);
  const controls = new OrbitControls(camera, renderer.domElement);
  const b64 = document.getElementById('glb').textContent.trim();
  const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
  new GLTFLoader().parse(bytes.buffer, '', (gltf) => {
    try { setup(gltf); } catch (e) { fail(e); }
  }, fail);

  function setup(gltf) {
    const root = gltf.scene;
    scene.add(root);
    const meshes = [];
    root.traverse((o) => { if (o.isMesh && o.morphTargetInfluences) meshes.push(o); });
    const dict = meshes.length ? meshes[0].morphTargetDictionary : {};
    const names = Object.keys(dict).sort((a, b) => dict[a] - dict[b]);
    // frame the face: camera in front (+z), looking at the bounding box centre
    root.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(root);
    if (params.has('probe') && meshes.length) {
      const pos = meshes[0].geometry.attributes.position;
      document.body.dataset.probe = JSON.stringify(params.get('probe').split(',').map((i) =>
        meshes[0].localToWorld(new THREE.Vector3().fromBufferAttribute(pos, parseInt(i))).toArray()));
    }
    const size = box.getSize(new THREE.Vector3()), centre = box.getCenter(new THREE.Vector3());
    const radius = Math.max(size.x, size.y, size.z) * 0.5 || 1;
    const dist = radius / Math.sin(THREE.MathUtils.degToRad(camera.fov * 0.5)) * 1.05;
    const az = THREE.MathUtils.degToRad(parseFloat(params.get('az') || '0'));
    camera.position.set(centre.x + dist * Math.sin(az), centre.y, centre.z + dist * Math.cos(az));
    camera.near = dist / 100; camera.far = dist * 100; camera.updateProjectionMatrix();
    controls.target.copy(centre); controls.update();

    // render on demand: a frame is drawn only when something changed (weights, camera, animation, size)
    let needsDraw = true;
    const invalidate = () => { needsDraw = true; };
    const afterDraw = [];  // hooks called with (start, end) of each draw, performance.now() ms
    const drawStats = window.nfrDraw = { frames: 0, ms: [] };  // draws so far, the last 1000 render() times
    controls.addEventListener('change', invalidate);
    const list = document.getElementById('names');
    const sliders = {};
    const setWeight = (name, w) => {
      const i = dict[name]; if (i === undefined) return false;
      for (const m of meshes) m.morphTargetInfluences[i] = w;
      const s = sliders[name]; s.input.value = w; s.out.value = Number(w).toFixed(2);
      invalidate();
      return true;
    };
    for (const name of names) {
      const li = document.createElement('li');
      const label = document.createElement('label'); label.className = 'name'; label.textContent = name; label.title = name;
      const input = document.createElement('input');
      Object.assign(input, { type: 'range', min: 0, max: 1, step: 0.01, value: meshes[0].morphTargetInfluences[dict[name]] });
      input.dataset.name = name; input.setAttribute('aria-label', name);
      const out = document.createElement('output'); out.value = Number(input.value).toFixed(2);
      input.addEventListener('input', () => { pause(); setWeight(name, parseFloat(input.value)); });
      li.append(label, input, out); list.appendChild(li);
      sliders[name] = { input, out };
    }
    document.getElementById('reset').onclick = () => { pause(); names.forEach((n) => setWeight(n, 0)); };
    let posCount = 0; root.traverse((o) => { if (o.isMesh) posCount += o.geometry.attributes.position.count; });
    document.getElementById('meta').textContent =
      `${posCount} vertices, ${names.length} blendshapes` + (gltf.animations.length ? `, ${gltf.animations[0].duration.toFixed(2)} s animation` : '');

    // animation
    let mixer = null, action = null, playing = false;
    const clock = new THREE.Clock();
    const timeInput = document.getElementById('time'), clockOut = document.getElementById('clock');
    const playButton = document.getElementById('play');
    function pause() { if (playing) { playing = false; playButton.textContent = 'play'; } }
    function showTime() {
      if (!action) return;
      timeInput.value = action.time; clockOut.textContent = action.time.toFixed(2) + ' s';
      for (const n of names) { const w = meshes[0].morphTargetInfluences[dict[n]]; sliders[n].input.value = w; sliders[n].out.value = w.toFixed(2); }
    }
    function seek(t) { if (!mixer) return; action.paused = false; action.time = t; mixer.update(0); showTime(); invalidate(); }
    if (gltf.animations.length) {
      document.getElementById('anim').hidden = false;
      mixer = new THREE.AnimationMixer(root);
      action = mixer.clipAction(gltf.animations[0]); action.play();
      timeInput.max = gltf.animations[0].duration;
      playButton.onclick = () => { playing = !playing; playButton.textContent = playing ? 'pause' : 'play'; clock.getDelta(); };
      timeInput.addEventListener('input', () => { pause(); seek(parseFloat(timeInput.value)); });
      seek(0);
    }
    // the URL fragment: weights, time, play
    let touched = false;
    for (const [k, v] of params) {
      if (k === 't') { seek(parseFloat(v)); touched = true; }
      else if (k !== 'play' && k !== 'az' && k !== 'probe' && setWeight(k, parseFloat(v))) touched = true;
    }
    if (mixer && !params.has('live') && (params.has('play') || !touched)) playButton.onclick();

    function resize() {
      const w = view.clientWidth, h = view.clientHeight;
      renderer.setSize(w, h, false); camera.aspect = w / h; camera.updateProjectionMatrix(); invalidate();
    }
    window.addEventListener('resize', resize); resize();
    renderer.setAnimationLoop(() => {
      const dt = clock.getDelta();
      if (mixer && playing) { mixer.update(dt); showTime(); needsDraw = true; }
      controls.update();  // 'change' (and so a draw) only when the camera moved
      if (!needsDraw) return;
      needsDraw = false;
      const t0 = performance.now();
      renderer.render(scene, camera);
      const t1 = performance.now();
      drawStats.frames += 1; drawStats.ms.push(t1 - t0);
      if (drawStats.ms.length > 1000) drawStats.ms.shift();
      for (const f of afterDraw) f(t0, t1);
    });
    window.nfrViewer = { names, setWeight, weights: () => Object.fromEntries(names.map((n) => [n, meshes[0].morphTargetInfluences[dict[n]]])),
                         seek, animated: !!mixer };
    if (params.has('live')) requestAnimationFrame(() => requestAnimationFrame(() => live(params.get('live'))));

    function live(url) {  // nfrtool live: weights from a WebSocket, acknowledged with what was applied
      const state = window.nfrLive = { url, connected: false, frames: 0, seq: -1, names: [], weights: {}, latency: [],
                                       drawn: [], draws: 0 };
      const status = document.getElementById('live'); status.hidden = false;
      const show = (s) => { status.textContent = 'live: ' + s; };
      const lower = Object.fromEntries(names.map((n) => [n.toLowerCase(), n]));
      let targets = null;  // per value: the morph target names it sets
      let pending = [];    // [seq, t] of the packets applied since the last draw
      const now = () => performance.timeOrigin + performance.now();
      let slidersAt = -1e9, slidersTimer = 0;
      const syncSliders = () => {
        slidersTimer = 0; slidersAt = performance.now();
        for (const n of names) { const w = meshes[0].morphTargetInfluences[dict[n]]; sliders[n].input.value = w; sliders[n].out.value = w.toFixed(2); }
      };
      const ws = new WebSocket(url);
      afterDraw.push((t0, t1) => {  // the first draw after a packet: its "drawn" latency, one message per draw
        if (!pending.length) return;
        const at = performance.timeOrigin + t1, seqs = pending.map((p) => p[0]), ts = pending.map((p) => p[1]);
        const lat = ts.map((t) => at - t);
        pending = [];
        state.draws += 1;
        for (const l of lat) state.drawn.push(l);
        if (state.drawn.length > 1000) state.drawn.splice(0, state.drawn.length - 1000);
        // and the next animation frame's start: by then this frame has gone to the compositor
        requestAnimationFrame(() => {
          const at2 = now();
          if (ws.readyState === 1) ws.send(JSON.stringify({ drawn: seqs, lat, next: ts.map((t) => at2 - t), render: t1 - t0 }));
        });
        // the sliders follow at most 10 times a second (the last state always): their layout and paint
        // would compete with the messages for the main thread
        if (!slidersTimer) slidersTimer = setTimeout(syncSliders, Math.max(0, 100 - (t1 - slidersAt)));
      });
      ws.onopen = () => { state.connected = true; show('connected to ' + url); };
      ws.onclose = () => { state.connected = false; show(`closed (${state.frames} frames)`); };
      ws.onerror = () => show('cannot connect to ' + url);
      ws.onmessage = (ev) => {  // apply at once; the draw waits for the next animation frame (one per frame)
        const msg = JSON.parse(ev.data);
        if (msg.names) {
          targets = msg.names.map((n) => (lower[n.toLowerCase()] !== undefined ? [lower[n.toLowerCase()]] : []));
          for (const [ict, j] of Object.entries(msg.ict || {})) {
            const k = lower[ict.toLowerCase()]; if (k !== undefined && !targets[j].includes(k)) targets[j].push(k);
          }
          state.names = msg.names; return;
        }
        if (!targets || !msg.w) return;
        pause();
        msg.w.forEach((w, j) => { for (const k of targets[j] || []) for (const m of meshes) m.morphTargetInfluences[dict[k]] = w; });
        const read = targets.map((ks) => (ks.length ? meshes[0].morphTargetInfluences[dict[ks[0]]] : null));
        const lat = now() - msg.t;
        invalidate(); pending.push([msg.seq, msg.t]);
        state.weights = Object.fromEntries(state.names.map((n, j) => [n, read[j]]));
        state.seq = msg.seq; state.frames += 1; state.latency.push(lat);
        if (state.latency.length > 1000) state.latency.shift();
        ws.send(JSON.stringify({ ack: msg.seq, lat, w: read }));
        if (state.frames % 15 === 1) show(`${state.frames} frames, ${lat.toFixed(1)} ms`);
      };
    }
    requestAnimationFrame(() => requestAnimationFrame(() => { document.body.dataset.ready = '1'; }));
  }
} catch (e) { fail(e); }
</script>
</body></html>
"""


def write_viewer(glb: str | Path, out: str | Path, title: str | None = None) -> Path:
    """Write a self-contained HTML viewer page for ``glb`` to ``out`` (atomically); returns ``out``."""
    page = viewer_page(glb, title)
    with atomic_path(out) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return Path(out)


def viewer_page(glb: str | Path, title: str | None = None) -> str:
    """The self-contained HTML viewer page for ``glb`` (a string; :class:`MeshError` when not a .glb)."""
    glb = Path(glb)
    if not glb.is_file():
        raise MeshError("no such file", glb)
    raw = glb.read_bytes()
    if raw[:4] != b"glTF":
        raise MeshError("not a binary glTF (.glb) file", glb)
    imports = json.dumps(_import_map())
    page = (_PAGE.replace("__IMPORTMAP__", imports.replace("</", "<\\/"))
            .replace("__THREE__", THREE_VERSION)
            .replace("__TITLE__", html.escape(title or glb.stem))
            .replace("__GLB__", base64.b64encode(raw).decode("ascii")))
    return page
