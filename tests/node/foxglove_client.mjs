// A Foxglove WebSocket viewer for the system tests: Foxglove's own client library
// (@foxglove/ws-protocol) over the `ws` package, subprotocol foxglove.sdk.v1.
//
//   node foxglove_client.mjs URL OUT.json WAIT_S KEEP
//
// Connects (retrying until WAIT_S), subscribes to every advertised channel, and when the
// server goes away (or WAIT_S passes) writes OUT.json: the server info, the advertised
// channels, per topic the message count and the first KEEP messages (log time [ns] and
// payload in base64), and the server times it broadcast.
import { writeFileSync } from "node:fs";
import wsProtocol from "@foxglove/ws-protocol"; // CommonJS: no named exports
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const [url, out, waitS, keepArg] = process.argv.slice(2);
const keep = Number(keepArg ?? 5);
const deadline = Date.now() + 1000 * Number(waitS ?? 60);
const result = { serverInfo: null, channels: [], topics: {}, times: [], errors: [] };
let done = false;

function finish() {
  if (done) return;
  done = true;
  writeFileSync(out, JSON.stringify(result));
  process.exit(0);
}

function connect() {
  const ws = new WebSocket(url, ["foxglove.sdk.v1"]);
  let opened = false;
  ws.on("open", () => { opened = true; });
  ws.on("error", () => {});
  ws.on("close", () => {
    if (opened) finish();
    else if (Date.now() < deadline) setTimeout(connect, 200);
    else { result.errors.push("never connected"); finish(); }
  });
  const client = new FoxgloveClient({ ws });
  const byId = new Map();
  client.on("serverInfo", (info) => { result.serverInfo = info; });
  client.on("advertise", (channels) => {
    for (const ch of channels) {
      result.channels.push(ch);
      const sub = client.subscribe(ch.id);
      byId.set(sub, ch);
      result.topics[ch.topic] = { count: 0, messages: [] };
    }
  });
  client.on("message", ({ subscriptionId, timestamp, data }) => {
    const ch = byId.get(subscriptionId);
    if (!ch) return;
    const entry = result.topics[ch.topic];
    entry.count += 1;
    if (entry.messages.length < keep) {
      const bytes = Buffer.from(data.buffer, data.byteOffset, data.byteLength);
      entry.messages.push({ log_time: timestamp.toString(), data: bytes.toString("base64") });
    }
  });
  client.on("time", ({ timestamp }) => {
    if (result.times.length < 10000) result.times.push(timestamp.toString());
  });
  client.on("error", (err) => { if (opened) result.errors.push(String(err)); });
}

setTimeout(finish, Math.max(0, deadline - Date.now()) + 1000);
connect();
