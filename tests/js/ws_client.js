// node ws_client.js PORT SECONDS -> connects to a Foxglove WebSocket server with the real
// @foxglove/ws-protocol client over `ws` (subprotocol foxglove.sdk.v1, the one foxglove-sdk
// 0.30 serves), subscribes to every advertised channel, decodes each message with the schema
// the server advertised (protobuf via protobufjs' descriptor loader, json as JSON), and prints
// one JSON object when the server closes the connection (or after SECONDS).
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const { WebSocket } = require("ws");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");

const [port, seconds = "60"] = process.argv.slice(2);
const ws = new WebSocket(`ws://127.0.0.1:${port}`, ["foxglove.sdk.v1"]);
const client = new FoxgloveClient({ ws });
const out = { serverInfo: null, advertised: [], messages: [], errors: [] };
const decoders = new Map();
const topics = new Map();
let done = false;
function finish(reason) {
  if (done) return;
  done = true;
  out.end = reason;
  // exit only once the pipe has taken everything (stdout to a pipe is asynchronous)
  process.stdout.write(JSON.stringify(out) + "\n", () => process.exit(0));
}
setTimeout(() => finish("timeout"), Number(seconds) * 1000);

function decoder(ch) {
  if (ch.encoding === "json") return (b) => JSON.parse(Buffer.from(b).toString("utf8"));
  if (ch.encoding === "protobuf") {
    const fds = descriptor.FileDescriptorSet.decode(Buffer.from(ch.schema, "base64"));
    const T = protobuf.Root.fromDescriptor(fds).lookupType(ch.schemaName);
    return (b) => T.toObject(T.decode(b), { longs: Number, defaults: true });
  }
  return (b) => ({ bytes: b.byteLength });
}

client.on("serverInfo", (info) => { out.serverInfo = { name: info.name }; });
client.on("advertise", (channels) => {
  for (const ch of channels) {
    out.advertised.push({ topic: ch.topic, encoding: ch.encoding, schemaName: ch.schemaName,
                          schemaEncoding: ch.schemaEncoding });
    const id = client.subscribe(ch.id);
    decoders.set(id, decoder(ch));
    topics.set(id, ch.topic);
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  try {
    out.messages.push({ topic: topics.get(subscriptionId), logTime: timestamp.toString(),
                        msg: decoders.get(subscriptionId)(bytes) });
  } catch (e) {
    out.errors.push(String(e));
  }
});
client.on("error", (e) => { out.errors.push(String(e?.message ?? e)); });
client.on("close", () => finish("closed"));
