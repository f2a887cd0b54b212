// A FAPC client in JavaScript, written from proto/ and docs/ alone: the proof that the
// contract stands on its own. tests/test_node_client.py runs it against a real server:
//
//   node tests/node/client.mjs 127.0.0.1:50051
//
// It loads proto/ at run time (@grpc/proto-loader, no generated code), checks health and
// ServerInfo, creates a session, streams a few synthetic RGB-D frames (raw RGB8 colour, raw
// little-endian uint16 depth; one of them bad, then sent again corrected under the same
// index), checks every result and the map, and closes the session. Exit 0 and a JSON
// summary on stdout when everything holds; exit 1 naming the first thing that does not.
import assert from "node:assert/strict";
import path from "node:path";
import { fileURLToPath } from "node:url";

import * as grpc from "@grpc/grpc-js";
import * as protoLoader from "@grpc/proto-loader";

const PROTO = path.resolve(path.dirname(fileURLToPath(import.meta.url)), "../../proto");
const W = 64, H = 48, FRAMES = 4, POINTS = 1024;
const LOAD = { keepCase: true, longs: Number, enums: String, defaults: true, includeDirs: [PROTO] };

function load(file) {
  return grpc.loadPackageDefinition(protoLoader.loadSync(file, LOAD));
}

// An Array message (little-endian bytes, dtype, shape) -> a typed array of its values.
const DTYPES = {
  DTYPE_UINT8: [1, (b, i) => b.readUInt8(i)],
  DTYPE_INT32: [4, (b, i) => b.readInt32LE(i)],
  DTYPE_INT64: [8, (b, i) => Number(b.readBigInt64LE(i))],
  DTYPE_FLOAT32: [4, (b, i) => b.readFloatLE(i)],
};

function decode(array, dtype, shape, what) {
  assert.equal(array.dtype, dtype, `${what}: dtype`);
  assert.deepEqual(array.shape.map(Number), shape, `${what}: shape`);
  const [size, read] = DTYPES[dtype];
  const count = shape.reduce((a, b) => a * b, 1);
  assert.equal(array.data.length, count * size, `${what}: bytes for shape ${shape}`);
  return Array.from({ length: count }, (_, i) => read(array.data, i * size));
}

// Frame i: a slanted, textured wall 1.5-2.3 m in front of the camera, which moves 3 cm to
// the right per frame. Pose: camera-to-world, row-major, camera in OpenCV axes, metres.
function frame(sessionId, index) {
  const color = Buffer.alloc(W * H * 3);
  const depth = Buffer.alloc(W * H * 2);
  for (let v = 0; v < H; v++) {
    for (let u = 0; u < W; u++) {
      const p = v * W + u;
      color.set([(u * 4) % 256, (v * 5) % 256, ((u + v) * 3) % 256], p * 3);
      depth.writeUInt16LE(Math.round(1500 + 10 * u + 3 * v), p * 2); // millimetres
    }
  }
  const matrix = [1, 0, 0, 0.03 * index, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1];
  return {
    session_id: sessionId, index, timestamp: index / 30,
    color: { encoding: "COLOR_ENCODING_RAW_RGB8", data: color, width: W, height: H },
    depth: { encoding: "DEPTH_ENCODING_RAW_UINT16", data: depth, width: W, height: H, scale: 0.001 },
    pose: { matrix },
  };
}

function unary(client, method, request, metadata = new grpc.Metadata()) {
  return new Promise((resolve, reject) =>
    client[method](request, metadata, { deadline: Date.now() + 60_000 },
      (error, reply) => (error ? reject(error) : resolve(reply))));
}

function streamFrames(client, sessionId, requests) {
  const metadata = new grpc.Metadata();
  metadata.set("x-fapc-session", sessionId); // optional: for a proxy that routes on it
  const call = client.StreamFrames(metadata);
  const results = [];
  return new Promise((resolve, reject) => {
    call.on("data", (r) => results.push(r));
    call.on("error", reject);
    call.on("end", () => resolve(results));
    for (const r of requests) call.write(r);
    call.end();
  });
}

function readMap(client, sessionId) {
  // chunks of 1024 points (the server's smallest): several for this map
  const call = client.GetMap({ session_id: sessionId, max_points_per_chunk: 1024 });
  const chunks = [];
  return new Promise((resolve, reject) => {
    call.on("data", (c) => chunks.push(c));
    call.on("error", reject);
    call.on("end", () => resolve(chunks));
  });
}

function checkResult(r, index) {
  assert.equal(r.status, "FRAME_STATUS_PROCESSED", `frame ${index}: ${JSON.stringify(r.error)}`);
  const n = r.num_points;
  assert.ok(n > 0, `frame ${index}: no points`);
  const ids = decode(r.point_ids, "DTYPE_INT64", [n], "point_ids");
  decode(r.xyz, "DTYPE_FLOAT32", [n, 3], "xyz");
  const labels = decode(r.labels, "DTYPE_UINT8", [n], "labels");
  const confidence = decode(r.confidence, "DTYPE_FLOAT32", [n], "confidence");
  assert.ok(labels.every((l) => l >= 0 && l <= 19), "labels in 0..19");
  assert.ok(confidence.every((c) => c >= 0 && c <= 1), "confidences in [0, 1]");
  assert.ok(ids.every((id) => id >= 0 && id < r.map_points), "ids are map rows");
  return { ids, labels, confidence };
}

async function main(target) {
  const { fapc } = load("fapc/v1/service.proto");
  const health = load("grpc/health/v1/health.proto").grpc.health.v1;
  const credentials = grpc.credentials.createInsecure();
  const client = new fapc.v1.SegmentationService(target, credentials);
  const checker = new health.Health(target, credentials);
  for (const service of ["", "fapc.v1.SegmentationService"]) {
    assert.equal((await unary(checker, "Check", { service })).status, "SERVING", `health of "${service}"`);
  }

  const info = await unary(client, "GetServerInfo", {});
  assert.equal(info.classes.length, 20, "ServerInfo.classes");
  assert.deepEqual(info.classes.slice(0, 2).map((c) => c.name), ["wall", "floor"]);
  assert.ok(info.classes.every((c) => [c.red, c.green, c.blue].every((x) => x >= 0 && x <= 255)));
  assert.equal(info.no_label, 255);

  const intrinsics = { fx: 55, fy: 55, cx: (W - 1) / 2, cy: (H - 1) / 2, width: W, height: H };
  const session = await unary(client, "CreateSession", {
    intrinsics, points_per_frame: POINTS, frame_errors: "FRAME_ERROR_POLICY_REPORT", name: "node",
  });
  const sid = session.session_id;
  assert.equal(session.last_frame_index, -1);

  // frame 1 first with a 15-value pose (rejected), then corrected under the same index
  const bad = frame(sid, 1);
  bad.pose.matrix = bad.pose.matrix.slice(0, 15);
  const requests = [frame(sid, 0), bad];
  for (let i = 1; i < FRAMES; i++) requests.push(frame("", i)); // later messages may omit the id
  const results = await streamFrames(client, sid, requests);
  assert.deepEqual(results.map((r) => Number(r.index)), [0, 1, 1, 2, 3]);
  assert.equal(results[1].status, "FRAME_STATUS_REJECTED");
  assert.equal(results[1].error.code, grpc.status.INVALID_ARGUMENT);
  assert.match(results[1].error.message, /pose/);
  const processed = results.filter((_, i) => i !== 1).map((r, i) => checkResult(r, i));

  const chunks = await readMap(client, sid);
  const total = Number(chunks[0].total_points);
  assert.ok(chunks.length > 1, "several chunks");
  const map = { ids: [], confidence: [], frames: [] };
  let offset = 0;
  for (const c of chunks) {
    const n = c.num_points;
    assert.equal(Number(c.offset), offset, "chunks in order");
    assert.equal(Number(c.total_points), total);
    decode(c.xyz, "DTYPE_FLOAT32", [n, 3], "map xyz");
    decode(c.color, "DTYPE_UINT8", [n, 3], "map color");
    map.ids.push(...decode(c.point_ids, "DTYPE_INT64", [n], "map point_ids"));
    map.confidence.push(...decode(c.confidence, "DTYPE_FLOAT32", [n], "map confidence"));
    map.frames.push(...decode(c.frames_observed, "DTYPE_INT32", [n], "frames_observed"));
    offset += n;
  }
  assert.equal(offset, total, "the chunks hold every point");
  assert.ok(map.ids.every((id, row) => id === row), "a point's id is its row");
  assert.ok(map.frames.every((f) => f >= 1 && f <= FRAMES), "frames_observed in 1..frames");
  const last = processed[processed.length - 1];
  assert.ok(last.ids.every((id, i) => map.confidence[id] === last.confidence[i]),
    "GetMap's confidences are the streamed ones");

  const closed = await unary(client, "CloseSession", { session_id: sid });
  assert.equal(Number(closed.map_points), total, "CloseSession's final map size");
  assert.ok(Number(closed.memory_bytes) > 0, "CloseSession's final memory");
  assert.equal(Number(closed.frames_processed), FRAMES);
  assert.equal(Number(closed.frames_rejected), 1);
  client.close();
  checker.close();
  return { session: sid, results: results.length, map_points: total, chunks: chunks.length };
}

main(process.argv[2] ?? "127.0.0.1:50051").then(
  (summary) => console.log(JSON.stringify(summary)),
  (error) => {
    console.error(`node client failed: ${error.stack ?? error}`);
    process.exit(1);
  },
);
