// adit web viewer: the map's mesh (updated block by block from `mesh?format=qmesh&since=V`), the
// runs' trajectories, and a drift plot (distance travelled vs predicted 1-sigma position error
// and, where the run has ground truth, the measured error). Served by aditd under /viewer/;
// bundled with three.js by the CMake build (server/web, esbuild), never committed bundled.
//
// URL parameters: ?map=NAME (default: the first map), &token=BEARER (when aditd has auth).
import * as THREE from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
import { drawDriftPlot, driftSeriesFromTrajectory } from './drift_plot.js';

const params = new URLSearchParams(window.location.search);
const token = params.get('token');
const POLL_MS = 500;
const RUN_COLOURS = [0xf5a623, 0x4fc3f7, 0x81c784, 0xe57373, 0xba68c8, 0xfff176];

const statusEl = document.getElementById('status');
const mapSelect = document.getElementById('map-select');
const runsEl = document.getElementById('runs');
const infoEl = document.getElementById('map-info');
const driftCanvas = document.getElementById('drift');

function setStatus(text, isError = false) {
  statusEl.textContent = text;
  statusEl.classList.toggle('error', isError);
}

async function request(path) {
  const headers = token ? { Authorization: `Bearer ${token}` } : {};
  const response = await fetch(path, { headers });
  if (!response.ok) {
    let message = `${response.status} ${response.statusText}`;
    try {
      const body = await response.json();
      if (body.error) message = `${body.error.code}: ${body.error.message}`;
    } catch (_) { /* not JSON */ }
    throw new Error(`${path}: ${message}`);
  }
  return response;
}
const getJson = async (path) => (await request(path)).json();

// --- scene -------------------------------------------------------------------------------
const container = document.getElementById('scene');
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
container.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x101318);
// The map's world frame is Z up (mines, tunnels); three.js is Y up: rotate the whole map.
const world = new THREE.Group();
world.rotation.x = -Math.PI / 2;
scene.add(world);
const meshGroup = new THREE.Group();
const trajectoryGroup = new THREE.Group();
world.add(meshGroup, trajectoryGroup);
scene.add(new THREE.HemisphereLight(0xdfe8ff, 0x30261c, 1.1));
const sun = new THREE.DirectionalLight(0xffffff, 1.4);
sun.position.set(1, 2, 1.5);
scene.add(sun);
const camera = new THREE.PerspectiveCamera(55, 1, 0.01, 5000);
camera.position.set(4, 3, 4);
const controls = new OrbitControls(camera, renderer.domElement);
controls.enableDamping = true;
const material = new THREE.MeshStandardMaterial({
  color: 0xb9c2cc, roughness: 0.85, metalness: 0.0, side: THREE.DoubleSide, flatShading: false,
});

function resize() {
  const w = container.clientWidth, h = container.clientHeight;
  renderer.setSize(w, h, false);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
}
window.addEventListener('resize', resize);

function animate() {
  controls.update();
  renderer.render(scene, camera);
  requestAnimationFrame(animate);
}

// --- mesh blocks ---------------------------------------------------------------------------
// One three.js mesh per map block, keyed "x,y,z" (the block's origin in voxels).
const blocks = new Map();
let meshVersion = null;  // version of the blocks we hold; null: nothing yet
let framed = false;

function decodeBase64(text) {
  const bin = atob(text);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; ++i) bytes[i] = bin.charCodeAt(i);
  return bytes.buffer;
}

// One block in the quantised encoding "qmesh" v1 (docs/api.md, "Quantised mesh blocks"):
// a 32-byte header (magic "AQM1", vertex count, triangle count, flags, origin_W, scale_m), int16
// positions relative to the origin, int8 normals (flag bit 0), padding to 4 bytes, uint16 or
// uint32 indices (flag bit 1). Returns a BufferGeometry in the map's world frame (metres).
function decodeQmeshBlock(buffer) {
  const view = new DataView(buffer);
  const magic = String.fromCharCode(...new Uint8Array(buffer, 0, 4));
  if (buffer.byteLength < 32 || magic !== 'AQM1') throw new Error(`not a qmesh block (${magic})`);
  const n = view.getUint32(4, true), t = view.getUint32(8, true), flags = view.getUint32(12, true);
  const origin = [view.getFloat32(16, true), view.getFloat32(20, true), view.getFloat32(24, true)];
  const scale = view.getFloat32(28, true);
  let offset = 32;
  const positions = new Float32Array(3 * n);
  for (let i = 0; i < 3 * n; ++i) positions[i] = origin[i % 3] + scale * view.getInt16(offset + 2 * i, true);
  offset += 6 * n;
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.BufferAttribute(positions, 3));
  if (flags & 1) {
    const normals = new Float32Array(3 * n);
    for (let i = 0; i < n; ++i) {
      const x = view.getInt8(offset + 3 * i), y = view.getInt8(offset + 3 * i + 1), z = view.getInt8(offset + 3 * i + 2);
      const len = Math.hypot(x, y, z) || 1;
      normals[3 * i] = x / len; normals[3 * i + 1] = y / len; normals[3 * i + 2] = z / len;
    }
    geometry.setAttribute('normal', new THREE.BufferAttribute(normals, 3));
    offset += 3 * n;
    offset = (offset + 3) & ~3;
  }
  const wide = (flags & 2) !== 0;
  const end = offset + 3 * t * (wide ? 4 : 2);
  if (end > buffer.byteLength) throw new Error(`qmesh block truncated (${buffer.byteLength} of ${end} bytes)`);
  // A copy: the indices' offset in `buffer` need not suit a typed array view of it.
  const indices = wide ? new Uint32Array(buffer.slice(offset, end)) : new Uint16Array(buffer.slice(offset, end));
  geometry.setIndex(new THREE.BufferAttribute(indices, 1));
  return geometry;
}

function removeBlock(key) {
  const old = blocks.get(key);
  if (!old) return;
  meshGroup.remove(old);
  old.geometry.dispose();
  blocks.delete(key);
}

function applyBlock(change) {
  const key = change.block.join(',');
  removeBlock(key);
  if (!change.triangle_count) return;
  const geometry = decodeQmeshBlock(decodeBase64(change.data));
  if (!geometry.attributes.normal) geometry.computeVertexNormals();
  const mesh = new THREE.Mesh(geometry, material);
  mesh.name = `block ${key}`;
  meshGroup.add(mesh);
  blocks.set(key, mesh);
}

function frameMesh() {
  const box = new THREE.Box3().setFromObject(meshGroup);
  if (box.isEmpty()) return;
  const centre = box.getCenter(new THREE.Vector3());
  const size = box.getSize(new THREE.Vector3()).length();
  controls.target.copy(centre);
  camera.position.copy(centre).add(new THREE.Vector3(0.6, 0.5, 0.6).multiplyScalar(size));
  camera.near = size / 1000;
  camera.far = size * 20;
  camera.updateProjectionMatrix();
  framed = true;
}

async function pollMesh(map) {
  const since = meshVersion === null ? 0 : meshVersion;
  // qmesh: a third of the GLB blocks' bytes (docs/api.md); every viewer receives each delta.
  const delta = await getJson(`/v1/maps/${encodeURIComponent(map)}/mesh?format=qmesh&since=${since}`);
  if (delta.reset || meshVersion === null) {
    for (const key of [...blocks.keys()]) removeBlock(key);
  }
  for (const key of delta.removed || []) removeBlock(key.join(','));
  for (const change of delta.changed || []) applyBlock(change);
  meshVersion = delta.version;
  if (!framed && blocks.size > 0) frameMesh();
  document.body.dataset.meshBlocks = String(blocks.size);
  document.body.dataset.meshVersion = String(meshVersion);
}

// --- trajectories and drift ------------------------------------------------------------------
function positionOf(T) {
  // T_W_S as 16 numbers, row-major (or nested rows).
  const flat = Array.isArray(T[0]) ? T.flat() : T;
  return new THREE.Vector3(flat[3], flat[7], flat[11]);
}

function drawTrajectory(index, poses) {
  const points = poses.map((p) => positionOf(p.T_W_S));
  const geometry = new THREE.BufferGeometry().setFromPoints(points);
  const line = new THREE.Line(geometry, new THREE.LineBasicMaterial({
    color: RUN_COLOURS[index % RUN_COLOURS.length],
  }));
  trajectoryGroup.add(line);
}

function updateRuns(runs) {
  runsEl.replaceChildren(...runs.map((run, i) => {
    const row = document.createElement('div');
    const swatch = document.createElement('span');
    swatch.className = 'swatch';
    swatch.style.background = `#${RUN_COLOURS[i % RUN_COLOURS.length].toString(16).padStart(6, '0')}`;
    const label = document.createElement('span');
    const d = run.drift;
    const sigma = d.sigma_position_m == null ? '' : `, 1σ ${d.sigma_position_m.toFixed(3)} m`;
    label.textContent = `${run.name}: ${d.distance_travelled_m.toFixed(2)} m, ${d.measurements} meas.${sigma}`;
    row.append(swatch, label);
    return row;
  }));
}

function updateInfo(info) {
  const rows = [
    ['mesh version', info.mesh_version], ['mesh blocks', info.mesh_blocks],
    ['voxels', info.voxel_count], ['acked / fused', `${info.acked_seq} / ${info.fused_seq}`],
    ['queue', info.queue_depth], ['voxel size', `${info.voxel_size_m} m`],
  ];
  infoEl.replaceChildren(...rows.map(([k, v]) => {
    const tr = document.createElement('tr');
    const a = document.createElement('td'), b = document.createElement('td');
    a.textContent = k;
    b.textContent = String(v);
    tr.append(a, b);
    return tr;
  }));
}

async function pollRuns(map, info) {
  const runs = [];
  for (const name of info.runs || []) {
    const base = `/v1/maps/${encodeURIComponent(map)}/runs/${encodeURIComponent(name)}`;
    const [trajectory, drift] = await Promise.all([getJson(`${base}/trajectory`), getJson(`${base}/drift`)]);
    runs.push({ name, poses: trajectory.poses || [], drift });
  }
  for (const child of [...trajectoryGroup.children]) {
    trajectoryGroup.remove(child);
    child.geometry.dispose();
  }
  runs.forEach((run, i) => drawTrajectory(i, run.poses));
  updateRuns(runs);
  const series = runs.map((run, i) => ({
    name: run.name,
    colour: `#${RUN_COLOURS[i % RUN_COLOURS.length].toString(16).padStart(6, '0')}`,
    ...(run.drift.series ? { points: run.drift.series } : driftSeriesFromTrajectory(run.poses, run.drift)),
  }));
  const drawn = drawDriftPlot(driftCanvas, series);
  driftCanvas.dataset.points = String(drawn);
}

// --- main loop -----------------------------------------------------------------------------
let currentMap = params.get('map');

async function refreshMaps() {
  const listing = await getJson('/v1/maps');
  const maps = Array.isArray(listing) ? listing : (listing.maps || []);
  const names = maps.map((m) => (typeof m === 'string' ? m : m.name));
  if (!currentMap && names.length) currentMap = names[0];
  if (mapSelect.options.length !== names.length) {
    mapSelect.replaceChildren(...names.map((n) => new Option(n, n, false, n === currentMap)));
  }
  return names;
}

mapSelect.addEventListener('change', () => {
  currentMap = mapSelect.value;
  meshVersion = null;
  framed = false;
});

async function tick() {
  try {
    const names = await refreshMaps();
    if (!currentMap || !names.includes(currentMap)) {
      setStatus(names.length ? `map ${currentMap} not found` : 'no maps yet', !!currentMap);
    } else {
      const info = await getJson(`/v1/maps/${encodeURIComponent(currentMap)}`);
      updateInfo(info);
      await pollMesh(currentMap);
      await pollRuns(currentMap, info);
      setStatus(`${currentMap}: version ${meshVersion}, ${blocks.size} blocks`);
    }
  } catch (err) {
    setStatus(String(err.message || err), true);
  }
  setTimeout(tick, POLL_MS);
}

resize();
animate();
tick();
