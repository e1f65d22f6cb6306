// A Foxglove WebSocket client (the official @foxglove/ws-protocol library) for the live bridge's
// tests: connects, subscribes to the given topics as soon as they are advertised, decodes every
// message with the channel's advertised ros2msg schema (@foxglove/rosmsg2-serialization) and
// prints one JSON summary line when every topic has `--count` messages or `--timeout` runs out.
//
//   node client.mjs --url ws://127.0.0.1:8765 --count 200 --timeout 60 /t2s/state /t2s/viz/vehicle
//
// It may be started before the server listens: it retries connecting every 100 ms until
// `--timeout`. Before connecting it prints {"ready": true}; on connecting {"connected":
// <subprotocol>}; once subscribed to every topic {"subscribed": [...]}. The summary gives, per
// topic, the wall time (ms since the epoch) of the subscription and of the first message.
import wsProtocol from "@foxglove/ws-protocol";
import rosmsg from "@foxglove/rosmsg";
import rosmsg2 from "@foxglove/rosmsg2-serialization";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;
const { parse } = rosmsg;
const { MessageReader } = rosmsg2;

const argv = process.argv.slice(2);
const opts = { url: "ws://127.0.0.1:8765", count: 200, timeout: 60 };
const topics = [];
for (let i = 0; i < argv.length; i++) {
  if (argv[i] === "--url") opts.url = argv[++i];
  else if (argv[i] === "--count") opts.count = Number(argv[++i]);
  else if (argv[i] === "--timeout") opts.timeout = Number(argv[++i]);
  else topics.push(argv[i]);
}

const stats = {};
for (const t of topics) {
  stats[t] = { decoded: 0, failed: 0, schemaName: null, encoding: null, schemaEncoding: null,
               first: null, last: null, lastLogTime: null, errors: [], subscribedAt: null,
               firstAt: null, resubscribed: 0 };
}
const readers = new Map(); // subscription id -> { topic, reader }
const watched = {}; // topic -> { id, reader } of its advertised channel
const statuses = []; // the server's status messages
const advertised = {};
let subprotocol = null;
const serverTime = { count: 0, last: null };

function summary(reason) {
  return JSON.stringify({ reason, subprotocol, serverTime, advertised, statuses, topics: stats });
}

function finish(reason, code) {
  process.stdout.write(summary(reason) + "\n");
  process.exit(code);
}

function toPlain(value) {
  return JSON.parse(JSON.stringify(value, (_k, v) => {
    if (typeof v === "bigint") return Number(v);
    if (ArrayBuffer.isView(v)) return Array.from(v);
    return v;
  }));
}

// Offer both subprotocols: the SDK server speaks foxglove.sdk.v1, older servers
// foxglove.websocket.v1 (the library's default).
const started = Date.now();
let client = null;
let ws = null;

function connect() {
  ws = new WebSocket(opts.url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
  let opened = false;
  ws.on("open", () => { opened = true; });
  ws.on("error", () => {});
  ws.on("close", () => {
    if (!opened && Date.now() - started < opts.timeout * 1000) setTimeout(connect, 100);
  });
  client = new FoxgloveClient({ ws });
  client.on("open", onOpen);
  client.on("error", (err) => {
    if (opened) process.stderr.write(`client error: ${err && err.message ? err.message : err}\n`);
  });
  client.on("close", () => { if (opened) finish("closed", 1); });
  client.on("advertise", onAdvertise);
  client.on("time", onTime);
  client.on("status", onStatus);
  client.on("message", onMessage);
}

function onOpen() {
  subprotocol = ws.protocol;
  process.stdout.write(JSON.stringify({ connected: subprotocol }) + "\n");
}

function onAdvertise(channels) {
  for (const ch of channels) {
    advertised[ch.topic] = { encoding: ch.encoding, schemaName: ch.schemaName,
                             schemaEncoding: ch.schemaEncoding };
    if (!(ch.topic in stats) || ch.topic in watched) continue;
    const s = stats[ch.topic];
    s.schemaName = ch.schemaName;
    s.encoding = ch.encoding;
    s.schemaEncoding = ch.schemaEncoding;
    let reader;
    try {
      reader = new MessageReader(parse(ch.schema, { ros2: true }));
    } catch (err) {
      s.errors.push(`schema: ${err.message}`);
      continue;
    }
    watched[ch.topic] = { id: ch.id, reader };
    subscribe(ch.topic);
    if (topics.every((t) => stats[t].subscribedAt !== null)) {
      process.stdout.write(JSON.stringify({ subscribed: topics }) + "\n");
    }
  }
}

// A channel the server has just created can be advertised to a client that connects at that
// moment before the server accepts subscriptions to it: it logs "attempted to subscribe to
// unknown channel" (and says so in a status message) and the subscription is lost. The client
// subscribes again to a channel that got nothing for a second while another topic streams.
function subscribe(topic) {
  const s = stats[topic];
  for (const [id, r] of readers) {
    if (r.topic === topic) {
      client.unsubscribe(id);
      readers.delete(id);
      s.resubscribed += 1;
    }
  }
  const { id: channelId, reader } = watched[topic];
  readers.set(client.subscribe(channelId), { topic, reader });
  s.subscribedAt = Date.now();
}

function onStatus(message) {
  if (statuses.length < 20) statuses.push(message.message);
  const m = /unknown channel(?: id)?:? *(\d+)/i.exec(message.message);
  if (m === null) return;
  for (const [topic, ch] of Object.entries(watched)) {
    if (ch.id === Number(m[1]) && stats[topic].decoded === 0) subscribe(topic);
  }
}

setInterval(() => {
  const streaming = topics.some((t) => stats[t].decoded > 0);
  for (const topic of Object.keys(watched)) {
    const s = stats[topic];
    if (streaming && s.decoded === 0 && Date.now() - s.subscribedAt > 1000) subscribe(topic);
  }
}, 250).unref();

function onTime({ timestamp }) {
  serverTime.count += 1;
  serverTime.last = Number(timestamp);
}
function onMessage({ subscriptionId, timestamp, data }) {
  const r = readers.get(subscriptionId);
  if (r === undefined) return;
  const s = stats[r.topic];
  try {
    const msg = r.reader.readMessage(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
    s.decoded += 1;
    if (s.firstAt === null) s.firstAt = Date.now();
    const plain = toPlain(msg);
    if (s.first === null) s.first = plain;
    s.last = plain;
    s.lastLogTime = Number(timestamp);
  } catch (err) {
    s.failed += 1;
    if (s.errors.length < 5) s.errors.push(err.message);
  }
  if (topics.every((t) => stats[t].decoded >= opts.count)) finish("count_reached", 0);
}

process.stdout.write(JSON.stringify({ ready: true }) + "\n");
connect();
setTimeout(() => finish("timeout", 2), opts.timeout * 1000);
process.on("SIGTERM", () => finish("terminated", 3));
