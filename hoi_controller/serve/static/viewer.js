// The hoi-serve viewer: the session's scene and agents live in 3D (z up, metres).
// Live mode (served by hoi-serve): a WebSocket session; pick a preset, add agents, click the
// scene to send the selected agent a root goal. Playback mode (served by hoi-view): plays
// /playback.json (joints at its fps) over its scene in a loop.
// URL parameters: token (servers bound beyond loopback), preset (scene to load at start),
// agents (how many agents to add at start, default 1).
import * as THREE from 'three';
import { OrbitControls } from '/static/vendor/three/OrbitControls.js';

const params = new URLSearchParams(location.search);
const $ = (id) => document.getElementById(id);
const state = { frames: 0, agents: new Map(), parents: [], selected: null, scene: null, mode: 'connecting' };
window.hoiViewer = state;  // for tests and the console
// where agent `id`'s pelvis is on the screen, in CSS pixels (null if unknown)
state.screenOf = (id) => {
  const a = state.agents.get(id);
  if (!a) return null;
  const p = new THREE.Vector3(...a.root).project(camera);
  return [(p.x + 1) / 2 * window.innerWidth, (1 - p.y) / 2 * window.innerHeight];
};
window.addEventListener('error', (e) => { $('error').textContent = `page error: ${e.message}`; });

// --- three.js scene -------------------------------------------------------------------------
const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
$('view').appendChild(renderer.domElement);
const world = new THREE.Scene();
world.background = new THREE.Color(0x20232a);
const camera = new THREE.PerspectiveCamera(50, 1, 0.05, 200);
camera.up.set(0, 0, 1);
camera.position.set(6, -7, 6);
const controls = new OrbitControls(camera, renderer.domElement);
controls.target.set(0, 0, 0.8);
controls.update();
controls.addEventListener('change', () => redraw());
world.add(new THREE.HemisphereLight(0xffffff, 0x404040, 2.0));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(3, -4, 8);
world.add(sun);
const ground = new THREE.Plane(new THREE.Vector3(0, 0, 1), 0);  // click target where no cell is hit

// draw only when something changed: software WebGL (headless, remote desktops) stays responsive
let drawPending = false;
function redraw() {
  if (drawPending) return;
  drawPending = true;
  requestAnimationFrame(() => { drawPending = false; renderer.render(world, camera); state.draws = (state.draws ?? 0) + 1; });
}

function resize() {
  const w = window.innerWidth, h = window.innerHeight;
  renderer.setSize(w, h);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  redraw();
}
window.addEventListener('resize', resize);
resize();

let cellMesh = null;
function showScene(msg) {
  if (cellMesh) { world.remove(cellMesh); cellMesh.geometry.dispose(); cellMesh.material.dispose(); }
  const u = msg.view_unit, o = msg.view_origin, cells = msg.view_cells;
  const geometry = new THREE.BoxGeometry(u, u, u);
  const material = new THREE.MeshLambertMaterial();
  cellMesh = new THREE.InstancedMesh(geometry, material, Math.max(cells.length, 1));
  cellMesh.count = cells.length;
  const m = new THREE.Matrix4(), color = new THREE.Color();
  let top = 0;
  for (const c of cells) top = Math.max(top, c[2]);
  cells.forEach((c, i) => {
    m.makeTranslation(o[0] + (c[0] + 0.5) * u, o[1] + (c[1] + 0.5) * u, o[2] + (c[2] + 0.5) * u);
    cellMesh.setMatrixAt(i, m);
    const z = o[2] + (c[2] + 0.5) * u;
    color.setHSL(0.58 - 0.45 * Math.min(Math.max(z / 2.0, 0), 1), 0.35, z <= 0 ? 0.32 : 0.55);
    cellMesh.setColorAt(i, color);
  });
  cellMesh.instanceMatrix.needsUpdate = true;
  if (cellMesh.instanceColor) cellMesh.instanceColor.needsUpdate = true;
  world.add(cellMesh);
  state.scene = msg.name;
  redraw();
}

const PALETTE = [0xff6b4a, 0x4ad0ff, 0xffd24a, 0x7dff4a, 0xd04aff, 0xff4aa8, 0x4affc3, 0xffffff];
function agentView(id) {
  let a = state.agents.get(id);
  if (a) return a;
  const color = PALETTE[state.agents.size % PALETTE.length];
  const n = Math.max(state.parents.length, 22);
  const joints = new THREE.InstancedMesh(new THREE.SphereGeometry(0.045, 10, 8),
                                         new THREE.MeshLambertMaterial({ color }), n);
  const bones = new THREE.LineSegments(new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color }));
  bones.geometry.setAttribute('position', new THREE.BufferAttribute(new Float32Array(n * 6), 3));
  world.add(joints); world.add(bones);
  a = { id, joints, bones, root: [0, 0, 0.9], reached: false };
  state.agents.set(id, a);
  refreshAgentPicker();
  return a;
}

function dropAgent(id) {
  const a = state.agents.get(id);
  if (!a) return;
  world.remove(a.joints); world.remove(a.bones);
  state.agents.delete(id);
  redraw();
  refreshAgentPicker();
}

function posePoints(a, joints) {
  const m = new THREE.Matrix4();
  joints.forEach((p, j) => { m.makeTranslation(p[0], p[1], p[2]); a.joints.setMatrixAt(j, m); });
  a.joints.instanceMatrix.needsUpdate = true;
  const pos = a.bones.geometry.attributes.position.array;
  state.parents.forEach((p, j) => {
    if (p < 0) return;
    pos.set(joints[j], j * 6); pos.set(joints[p], j * 6 + 3);
  });
  a.bones.geometry.attributes.position.needsUpdate = true;
  a.bones.geometry.computeBoundingSphere();
  a.root = joints[0];
  redraw();
}

const goalMarker = new THREE.Mesh(new THREE.RingGeometry(0.15, 0.22, 32),
                                  new THREE.MeshBasicMaterial({ color: 0x7dff4a, side: THREE.DoubleSide }));
goalMarker.visible = false;
world.add(goalMarker);

function refreshAgentPicker() {
  const pick = $('agent');
  const keep = state.selected;
  pick.innerHTML = '';
  for (const id of state.agents.keys()) pick.add(new Option(`agent ${id}`, String(id)));
  if (keep !== null && state.agents.has(keep)) pick.value = String(keep);
  else if (state.agents.size) { state.selected = [...state.agents.keys()].at(-1); pick.value = String(state.selected); }
  else state.selected = null;
}
$('agent').addEventListener('change', (e) => { state.selected = Number(e.target.value); });


// --- live mode: the WebSocket session -------------------------------------------------------
let ws = null, nextId = 1;
function send(msg) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ id: nextId++, ...msg }));
}

function addAgent() {
  const k = state.agents.size;
  const angle = k * 2.4;
  const r = k ? 0.8 + 0.25 * k : 0;
  send({ type: 'add_agents', agents: [{ position: [r * Math.cos(angle), r * Math.sin(angle), 0], heading: 0 }] });
}

function connect() {
  const token = params.get('token');
  const url = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws` +
              (token ? `?token=${encodeURIComponent(token)}` : '');
  ws = new WebSocket(url);
  let startAgents = Number(params.get('agents') ?? 1);
  ws.onopen = () => send({ type: 'hello', version: 1, mode: 'realtime' });
  ws.onclose = (e) => { state.mode = 'closed'; $('status').textContent = `closed (${e.code}) ${e.reason}`; };
  ws.onmessage = (event) => {
    const msg = JSON.parse(event.data);
    state.received = (state.received ?? 0) + 1;
    state.last = msg.type;
    if (msg.type === 'welcome') {
      state.mode = 'live';
      state.parents = msg.joint_parents;
      const pick = $('preset');
      for (const name of msg.presets) pick.add(new Option(name, name));
      const first = params.get('preset') ?? msg.presets[0];
      pick.value = first;
      send({ type: 'scene', preset: first });
    } else if (msg.type === 'scene_ready') {
      showScene(msg);
      for (; startAgents > 0; startAgents--) addAgent();
    } else if (msg.type === 'agents_added') {
      for (const id of msg.agents) agentView(id);
    } else if (msg.type === 'agents_removed') {
      for (const id of msg.agents) dropAgent(id);
    } else if (msg.type === 'frame') {
      state.frames++;
      for (const a of msg.agents) {
        const view = agentView(a.id);
        posePoints(view, a.joints);
        view.reached = a.reached;
      }
      const sel = state.agents.get(state.selected);
      $('status').textContent = `scene ${state.scene}  t ${msg.t.toFixed(1)} s\nagents ${msg.agents.length}` +
        (sel ? `  root ${sel.root.map((v) => v.toFixed(2)).join(' ')}` : '');
    } else if (msg.type === 'ack') {
      state.acked = (state.acked ?? 0) + 1;
    } else if (msg.type === 'error') {
      $('error').textContent = `${msg.request ?? ''} ${msg.field}: ${msg.message}`;
    }
  };
}

$('preset').addEventListener('change', (e) => send({ type: 'scene', preset: e.target.value }));
$('add').addEventListener('click', addAgent);
$('clear').addEventListener('click', () => {
  if (state.selected !== null) send({ type: 'clear_goal', agents: [state.selected] });
  goalMarker.visible = false;
  redraw();
});

// a click (not a drag) on the scene sends the selected agent a root goal there
const pointer = new THREE.Vector2(), ray = new THREE.Raycaster();
let downAt = null;
renderer.domElement.addEventListener('pointerdown', (e) => { downAt = [e.clientX, e.clientY]; });
renderer.domElement.addEventListener('pointerup', (e) => {
  if (!downAt || Math.hypot(e.clientX - downAt[0], e.clientY - downAt[1]) > 5) return;
  if (state.mode !== 'live' || state.selected === null) return;
  pointer.set((e.clientX / window.innerWidth) * 2 - 1, -(e.clientY / window.innerHeight) * 2 + 1);
  ray.setFromCamera(pointer, camera);
  const hit = new THREE.Vector3();
  const hits = cellMesh ? ray.intersectObject(cellMesh) : [];
  if (hits.length) hit.copy(hits[0].point); else if (!ray.ray.intersectPlane(ground, hit)) return;
  const agent = state.agents.get(state.selected);
  const height = agent ? agent.root[2] - (agent.floor ?? 0) : 0.9;
  const floor = Math.max(hit.z, 0);
  send({ type: 'goal', agent: state.selected, root: [hit.x, hit.y, floor + height] });
  goalMarker.position.set(hit.x, hit.y, floor + 0.01);
  goalMarker.visible = true;
  redraw();
  state.lastGoal = [hit.x, hit.y, floor + height];
});

// --- playback mode (hoi-view) ----------------------------------------------------------------
async function playback() {
  const data = await (await fetch('/playback.json')).json();
  state.mode = 'playback';
  state.parents = data.joint_parents;
  $('panel').querySelectorAll('label').forEach((l) => { l.style.display = 'none'; });
  showScene(data.scene);
  const view = agentView(0);
  const start = performance.now();
  const frames = data.joints.length;
  const tick = () => {
    const f = Math.floor(((performance.now() - start) / 1000) * data.fps) % frames;
    posePoints(view, data.joints[f]);
    state.frames++;
    $('status').textContent = `${data.name}\nframe ${f + 1} / ${frames} at ${data.fps} fps`;
    requestAnimationFrame(tick);
  };
  tick();
}

fetch('/healthz').then((r) => r.json()).then((h) => (h.mode === 'view' ? playback() : connect()));
