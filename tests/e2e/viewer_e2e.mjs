// End-to-end test of the web viewer: a real aditd on 127.0.0.1, fed over REST by a simulated
// scanning run (a sensor driving down a circular tunnel, point fans on the wall, pose
// covariance growing with distance), and Debian's headless chromium driven by playwright-core.
// Waits for geometry, checks the WebGL canvas is not blank, that the drift plot has points and
// that the mesh updates live while ingest goes on, and saves a screenshot.
//
//   node viewer_e2e.mjs --aditd PATH --out DIR [--web DIR] [--chromium /usr/bin/chromium]
import { spawn } from 'node:child_process';
import { mkdtempSync, mkdirSync, rmSync } from 'node:fs';
import { tmpdir } from 'node:os';
import { join } from 'node:path';
import { createInterface } from 'node:readline';
import { chromium } from 'playwright-core';

function arg(name, fallback) {
  const i = process.argv.indexOf(`--${name}`);
  return i > 0 ? process.argv[i + 1] : fallback;
}
const aditdPath = arg('aditd');
const outDir = arg('out', '.');
const chromiumPath = arg('chromium', '/usr/bin/chromium');
const webDir = arg('web');  // default: the bundle aditd was built with
if (!aditdPath) {
  console.error('usage: node viewer_e2e.mjs --aditd PATH --out DIR');
  process.exit(2);
}

let server = null;
let browser = null;
let diagnose = async () => {};  // set once the page is open: screenshot + status on failure
const dataDir = mkdtempSync(join(tmpdir(), 'adit-e2e-'));

function fail(message) {
  console.error(`FAIL: ${message}`);
  throw new Error(message);
}

async function startServer() {
  const args = ['--http', '127.0.0.1:0', '--grpc', '127.0.0.1:0', '--data', dataDir];
  if (webDir) args.push('--web', webDir);
  server = spawn(aditdPath, args, { stdio: ['ignore', 'pipe', 'inherit'] });
  const lines = createInterface({ input: server.stdout });
  return new Promise((resolve, reject) => {
    const timer = setTimeout(() => reject(new Error('aditd did not print its ports within 30 s')), 30000);
    server.on('exit', (code) => reject(new Error(`aditd exited early with ${code}`)));
    lines.on('line', (line) => {
      const m = line.match(/http 127\.0\.0\.1:(\d+)/);
      if (m) {
        clearTimeout(timer);
        resolve(`http://127.0.0.1:${m[1]}`);
      }
    });
  });
}

async function call(base, method, path, body) {
  const response = await fetch(base + path, {
    method,
    headers: body ? { 'Content-Type': 'application/json' } : {},
    body: body ? JSON.stringify(body) : undefined,
  });
  const text = await response.text();
  if (!response.ok) fail(`${method} ${path}: ${response.status} ${text}`);
  return text ? JSON.parse(text) : {};
}

// One scan of the simulated run: the sensor at x = s along a tunnel of radius 2 m (axis x, at
// z = 0), a fan of rays in the y-z plane hitting the wall; 1-sigma position error 2 % of s.
function scan(k) {
  const s = 0.25 * k;
  const points = [];
  for (let i = 0; i < 360; ++i) {
    const a = (i / 360) * 2 * Math.PI;
    for (const dx of [-0.6, -0.3, 0, 0.3, 0.6]) {
      const r = 2.0 + 0.05 * Math.sin(3 * a + 0.7 * (s + dx));  // a slightly rough wall
      points.push([dx, r * Math.cos(a), r * Math.sin(a)]);
    }
  }
  const sigma = 0.02 * s + 0.001;
  const covariance = new Array(36).fill(0);
  for (let d = 0; d < 3; ++d) covariance[d * 7] = (sigma * sigma) / 3;
  for (let d = 3; d < 6; ++d) covariance[d * 7] = 1e-6 * (1 + k);
  return {
    kind: 'points', view_id: k + 1, stamp_ns: k * 142857142,
    T_W_S: [1, 0, 0, s, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
    covariance, origin_S: [0, 0, 0], points_S: points, sigma_m: 0.005,
  };
}

async function ingest(base, from, to) {
  for (let k = from; k < to; ++k) {
    await call(base, 'POST', '/v1/maps/e2e/runs/sim/measurements', { measurements: [scan(k)] });
  }
}

async function main() {
  const base = await startServer();
  console.log(`aditd at ${base}`);
  await call(base, 'POST', '/v1/maps', { name: 'e2e', voxel_size_m: 0.1, truncation_m: 0.3 });
  await call(base, 'POST', '/v1/maps/e2e/runs', { name: 'sim' });
  await ingest(base, 0, 20);

  browser = await chromium.launch({
    executablePath: chromiumPath,
    args: ['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist'],
  });
  const page = await browser.newPage({ viewport: { width: 1200, height: 720 } });
  const pageErrors = [];
  page.on('pageerror', (e) => pageErrors.push(String(e)));
  page.on('console', (m) => { if (m.type() === 'error') pageErrors.push(m.text()); });
  // The viewer polls the quantised delta blocks (docs/api.md, "Quantised mesh blocks").
  const meshFormats = new Set();
  page.on('request', (r) => {
    const u = new URL(r.url());
    if (u.pathname.endsWith('/mesh')) meshFormats.add(u.searchParams.get('format'));
  });
  await page.goto(`${base}/viewer/?map=e2e`);
  diagnose = async () => {
    mkdirSync(outDir, { recursive: true });
    await page.screenshot({ path: join(outDir, 'viewer_e2e_failure.png') }).catch(() => {});
    const status = await page.evaluate(() => document.getElementById('status').textContent).catch(() => '?');
    console.error(`viewer status: ${status}; page errors: ${pageErrors.join('; ') || 'none'}`);
  };

  // Geometry arrives, the drift plot has points.
  await page.waitForFunction(() => Number(document.body.dataset.meshBlocks || 0) > 0, null, { timeout: 60000 });
  await page.waitForFunction(() => Number(document.getElementById('drift').dataset.points) > 0, null, { timeout: 30000 });
  const version1 = Number(await page.evaluate(() => document.body.dataset.meshVersion));

  // Live: more of the run arrives while the page is open; the viewer picks up the new blocks.
  const blocks1 = Number(await page.evaluate(() => document.body.dataset.meshBlocks));
  await ingest(base, 20, 40);
  await page.waitForFunction((v) => Number(document.body.dataset.meshVersion) > v, version1, { timeout: 60000 });
  await page.waitForFunction((b) => Number(document.body.dataset.meshBlocks) > b, blocks1, { timeout: 60000 });
  await page.waitForTimeout(1500);  // let the render loop draw the newest blocks

  // The WebGL canvas is not blank: count pixels that differ from the background colour.
  const lit = await page.evaluate(() => {
    const gl = document.querySelector('#scene canvas');
    const c = document.createElement('canvas');
    c.width = gl.width; c.height = gl.height;
    const ctx = c.getContext('2d');
    ctx.drawImage(gl, 0, 0);
    const px = ctx.getImageData(0, 0, c.width, c.height).data;
    let differing = 0;
    for (let i = 0; i < px.length; i += 4) {
      if (Math.abs(px[i] - 0x10) + Math.abs(px[i + 1] - 0x13) + Math.abs(px[i + 2] - 0x18) > 24) ++differing;
    }
    return differing / (px.length / 4);
  });
  const points = Number(await page.evaluate(() => document.getElementById('drift').dataset.points));
  const blocks = Number(await page.evaluate(() => document.body.dataset.meshBlocks));
  mkdirSync(outDir, { recursive: true });
  const shot = join(outDir, 'viewer_e2e.png');
  await page.screenshot({ path: shot });
  console.log(`mesh blocks ${blocks}, drift points ${points}, canvas lit fraction ${lit.toFixed(3)}, screenshot ${shot}`);
  if (lit < 0.02) fail(`the mesh canvas is blank (${(lit * 100).toFixed(2)} % of pixels differ from the background)`);
  if (points < 20) fail(`the drift plot has ${points} points, expected one per scan`);
  if (pageErrors.length) fail(`page errors: ${pageErrors.join('; ')}`);
  if (meshFormats.size !== 1 || !meshFormats.has('qmesh')) fail(`mesh polls used formats ${[...meshFormats].join(', ')}, expected qmesh`);
  console.log('PASS');
}

let code = 0;
try {
  await main();
} catch (e) {
  console.error(e.stack || String(e));
  await diagnose();
  code = 1;
} finally {
  if (browser) await browser.close().catch(() => {});
  if (server && server.exitCode === null) {
    server.kill('SIGTERM');
    await new Promise((r) => { server.once('exit', r); setTimeout(r, 10000); });
  }
  rmSync(dataDir, { recursive: true, force: true });
}
process.exit(code);
