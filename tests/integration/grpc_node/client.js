// gRPC client test for aditd, from Node: loads proto/adit/v1/*.proto at run time with
// @grpc/proto-loader (so the .proto files are checked as a client in another language sees
// them), starts a real aditd on 127.0.0.1 with a temp data dir, and then
//   * checks the grpc.health.v1 service reports SERVING,
//   * creates a map and a run,
//   * streams ingest batches over IngestStream and checks one ack per batch, in order,
//   * gets the mesh as PLY and checks it parses (magic, vertex count > 0),
//   * checks an error status (unknown map -> NOT_FOUND) and the error field trailer,
//   * stops aditd with SIGTERM and checks it exits 0.
// Usage: node client.js ADITD_BINARY PROTO_DIR
'use strict';

const assert = require('node:assert/strict');
const { spawn } = require('node:child_process');
const fs = require('node:fs');
const os = require('node:os');
const path = require('node:path');
const grpc = require('@grpc/grpc-js');
const protoLoader = require('@grpc/proto-loader');

const [aditd, protoDir] = process.argv.slice(2);
if (!aditd || !protoDir) {
  console.error('usage: node client.js ADITD_BINARY PROTO_DIR');
  process.exit(2);
}

// 64-bit integers as strings: mesh versions use all 64 bits (start time in the high bits).
const loaderOptions = { keepCase: true, longs: String, enums: String, defaults: true, oneofs: true };
const adit = grpc.loadPackageDefinition(
  protoLoader.loadSync(['adit/v1/map_service.proto'], { ...loaderOptions, includeDirs: [protoDir] })
).adit.v1;
const health = grpc.loadPackageDefinition(
  protoLoader.loadSync(path.join(__dirname, 'health.proto'), loaderOptions)
).grpc.health.v1;

function startAditd(dataDir, extra = []) {
  return new Promise((resolve, reject) => {
    const child = spawn(aditd, ['--http', '127.0.0.1:0', '--grpc', '127.0.0.1:0', '--data', dataDir, ...extra],
      { stdio: ['ignore', 'pipe', 'inherit'] });
    let out = '';
    const timer = setTimeout(() => reject(new Error('aditd did not print its ports: ' + out)), 30000);
    child.on('error', reject);
    child.on('exit', (code) => reject(new Error('aditd exited early with ' + code)));
    child.stdout.on('data', (chunk) => {
      out += chunk.toString();
      const m = out.match(/aditd: http 127\.0\.0\.1:(\d+) grpc 127\.0\.0\.1:(\d+)\n/);
      if (m) {
        clearTimeout(timer);
        child.removeAllListeners('exit');
        resolve({ child, http: Number(m[1]), grpc: Number(m[2]) });
      }
    });
  });
}

const N = (x) => Number(x);  // a small 64-bit count
const unary = (client, method, req, metadata = new grpc.Metadata()) => new Promise((resolve, reject) => {
  client[method](req, metadata, (err, res) => (err ? reject(err) : resolve(res)));
});

function bearer(token) {
  const md = new grpc.Metadata();
  md.set('authorization', 'Bearer ' + token);
  return md;
}

// A wall of points at z = 1 m in front of the sensor, seen from poses shifted along x.
function batch(k) {
  const points = [];
  for (let i = 0; i < 40; ++i) {
    for (let j = 0; j < 40; ++j) points.push(-0.4 + i * 0.02, -0.4 + j * 0.02, 1.0);
  }
  const dx = 0.01 * k;
  return {
    map: 'm1', run: 'r1', client_batch_id: 100 + k,
    measurements: [{
      view_id: k + 1, stamp_ns: k * 1000000,
      T_W_S: [1, 0, 0, dx, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
      points: { origin_S: [0, 0, 0], points_S: points, sigma_m: [0.001] },
    }],
  };
}

async function main() {
  const dataDir = fs.mkdtempSync(path.join(os.tmpdir(), 'adit-grpc-node-'));
  const server = await startAditd(dataDir);
  const exited = new Promise((resolve) => server.child.on('exit', (code, sig) => resolve({ code, sig })));
  const target = `127.0.0.1:${server.grpc}`;
  const creds = grpc.credentials.createInsecure();
  const client = new adit.MapService(target, creds);
  const healthClient = new health.Health(target, creds);
  let checks = 0;
  try {
    const h = await unary(healthClient, 'Check', { service: '' });
    assert.equal(h.status, 'SERVING');
    const hs = await unary(healthClient, 'Check', { service: 'adit.v1.MapService' });
    assert.equal(hs.status, 'SERVING');
    checks++;

    const map = await unary(client, 'CreateMap', { name: 'm1', config: { voxel_size_m: 0.02, truncation_m: 0.06 } });
    assert.equal(map.name, 'm1');
    assert.ok(Math.abs(map.config.voxel_size_m - 0.02) < 1e-12);
    const run = await unary(client, 'CreateRun', { map: 'm1', name: 'r1' });
    assert.equal(run.name, 'r1');
    checks++;

    // Bidi ingest stream: one ack per batch, in order, increasing seq.
    const acks = await new Promise((resolve, reject) => {
      const got = [];
      const call = client.IngestStream();
      call.on('data', (ack) => got.push(ack));
      call.on('error', reject);
      call.on('end', () => resolve(got));
      for (let k = 0; k < 5; ++k) call.write(batch(k));
      call.end();
    });
    assert.equal(acks.length, 5);
    acks.forEach((a, k) => {
      assert.equal(N(a.client_batch_id), 100 + k);
      assert.equal(N(a.measurements), 1);
      if (k > 0) assert.ok(N(a.acked_seq) > N(acks[k - 1].acked_seq), 'acked_seq increases');
    });
    const r = await unary(client, 'GetRun', { map: 'm1', run: 'r1' });
    assert.equal(N(r.acked_seq), N(acks[4].acked_seq));
    assert.equal(N(r.acked_measurements), 5);
    checks++;

    // The mesh: poll until every batch is fused, then check the PLY.
    let info;
    for (let i = 0; i < 200; ++i) {
      info = await unary(client, 'GetMap', { map: 'm1' });
      if (N(info.fused_seq) >= N(acks[4].acked_seq)) break;
      await new Promise((res) => setTimeout(res, 50));
    }
    assert.ok(N(info.fused_seq) >= N(acks[4].acked_seq), 'batches fused');
    const mesh = await unary(client, 'GetMesh', { map: 'm1', format: 'MESH_FORMAT_PLY' });
    const head = mesh.data.subarray(0, Math.min(mesh.data.length, 512)).toString('latin1');
    assert.ok(head.startsWith('ply\n'), 'PLY magic');
    const m = head.match(/element vertex (\d+)/);
    assert.ok(m && Number(m[1]) > 0, 'PLY has vertices');
    assert.equal(Number(m[1]), N(mesh.vertex_count));
    assert.ok(BigInt(mesh.version) > 0n);
    checks++;

    // WatchMesh: the first update carries every block; ingesting more produces another update
    // with changed blocks and a newer version.
    const watch = client.WatchMesh({ map: 'm1', format: 'MESH_FORMAT_PLY', poll_ms: 20 });
    const updates = [];
    let wake = null;
    watch.on('data', (u) => { updates.push(u); if (wake) wake(); });
    watch.on('error', () => {});  // CANCELLED below
    const nextUpdate = async (n) => {
      for (let i = 0; i < 400 && updates.length < n; ++i) {
        await new Promise((res) => { wake = res; setTimeout(res, 25); });
      }
      assert.ok(updates.length >= n, `got ${updates.length} mesh updates, wanted ${n}`);
      return updates[n - 1];
    };
    const first = await nextUpdate(1);
    assert.ok(first.changed.length > 0, 'first update has every block');
    assert.ok(first.changed[0].data.subarray(0, 4).toString('latin1') === 'ply\n');
    const more = batch(9);
    more.measurements[0].T_W_S[3] = 0.5;  // a part of the wall not seen yet
    await unary(client, 'Ingest', more);
    const second = await nextUpdate(2);
    assert.ok(BigInt(second.version) > BigInt(first.version), 'newer mesh version');
    assert.ok(second.changed.length > 0, 'the new scan changed blocks');
    watch.cancel();
    // The same stream in the quantised block format (docs/api.md: magic AQM1, then the counts).
    const qwatch = client.WatchMesh({ map: 'm1', format: 'MESH_FORMAT_QMESH', poll_ms: 20 });
    const qfirst = await new Promise((resolve, reject) => {
      qwatch.on('data', resolve);
      qwatch.on('error', reject);
    });
    assert.ok(qfirst.changed.length > 0, 'the qmesh watch sends every block first');
    const qb = qfirst.changed[0].data;
    assert.equal(qb.subarray(0, 4).toString('latin1'), 'AQM1');
    assert.ok(qb.readUInt32LE(4) > 0 && qb.readUInt32LE(8) > 0, 'qmesh block has geometry');
    qwatch.on('error', () => {});  // CANCELLED
    qwatch.cancel();
    checks++;

    const traj = await unary(client, 'GetTrajectory', { map: 'm1', run: 'r1' });
    assert.equal(traj.poses.length, 6);
    assert.equal(traj.poses[0].T_W_S.length, 16);
    const drift = await unary(client, 'GetDrift', { map: 'm1', run: 'r1' });
    assert.equal(N(drift.measurements), 6);
    assert.ok(drift.distance_travelled_m > 0);
    const views = await unary(client, 'GetViews', { map: 'm1', x: 0, y: 0, z: 1 });
    assert.ok(views.views.some((v) => v.view_id === 1), 'view 1 saw the wall centre');
    const snap = await unary(client, 'Snapshot', { map: 'm1' });
    assert.ok(N(snap.seq) >= 6);
    const maps = await unary(client, 'ListMaps', {});
    assert.deepEqual(maps.maps.map((m) => m.name), ['m1']);
    checks++;

    // Errors carry the status map's code and the field.
    await assert.rejects(unary(client, 'GetMap', { map: 'nope' }), (err) => {
      assert.equal(err.code, grpc.status.NOT_FOUND);
      return true;
    });
    await assert.rejects(unary(client, 'CreateMap', { name: 'bad/name', config: {} }), (err) => {
      assert.equal(err.code, grpc.status.INVALID_ARGUMENT);
      assert.deepEqual(err.metadata.get('adit-error-field'), ['name']);
      return true;
    });
    checks++;
    // A watch left open across SIGTERM: the server ends it and still exits 0.
    const open = client.WatchMesh({ map: 'm1', poll_ms: 20 });
    var openEnded = new Promise((resolve) => {
      open.on('data', () => {});
      open.on('end', () => resolve('end'));
      open.on('error', (e) => resolve('error ' + e.code));
    });
    await new Promise((res) => setTimeout(res, 100));
  } finally {
    server.child.kill('SIGTERM');
  }
  const { code, sig } = await exited;
  assert.equal(await openEnded, 'end', 'the open WatchMesh stream ends with OK at shutdown');
  client.close();
  healthClient.close();
  assert.equal(sig, null, 'aditd not killed by a signal');
  assert.equal(code, 0, 'aditd exits 0 on SIGTERM');
  checks++;

  // Bearer tokens over gRPC metadata.
  const configPath = path.join(dataDir, 'auth.json');
  fs.writeFileSync(configPath, JSON.stringify({ tokens: [
    { token: 'rtok', scopes: ['read'] }, { token: 'wtok', scopes: ['write'] }] }));
  const authed = await startAditd(path.join(dataDir, 'authed'), ['--config', configPath]);
  const authedExit = new Promise((resolve) => authed.child.on('exit', (c) => resolve(c)));
  const c2 = new adit.MapService(`127.0.0.1:${authed.grpc}`, creds);
  const h2 = new health.Health(`127.0.0.1:${authed.grpc}`, creds);
  try {
    await assert.rejects(unary(c2, 'ListMaps', {}), (e) => e.code === grpc.status.UNAUTHENTICATED);
    await assert.rejects(unary(c2, 'CreateMap', { name: 'a', config: {} }, bearer('rtok')),
      (e) => e.code === grpc.status.PERMISSION_DENIED);
    await unary(c2, 'CreateMap', { name: 'a', config: {} }, bearer('wtok'));
    const listed = await unary(c2, 'ListMaps', {}, bearer('rtok'));
    assert.equal(listed.maps.length, 1);
    assert.equal((await unary(h2, 'Check', { service: '' })).status, 'SERVING');  // no token
    checks++;
  } finally {
    c2.close();
    h2.close();
    authed.child.kill('SIGTERM');
  }
  assert.equal(await authedExit, 0);
  fs.rmSync(dataDir, { recursive: true, force: true });
  console.log(`${checks} passed, 0 failed`);
}

main().catch((err) => {
  console.error(err);
  console.log('0 passed, 1 failed');
  process.exit(1);
});
