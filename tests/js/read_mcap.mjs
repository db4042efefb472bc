// node read_mcap.mjs FILE -> one JSON object on stdout: every channel (topic, encodings, schema
// name, count) and every message of the protobuf channels decoded with its own schema record.
// Reads with @mcap/core's indexed reader, decodes with @mcap/support's descriptor loader.
import { createRequire } from "node:module";
import { open } from "node:fs/promises";

const require = createRequire(process.env.NODE_MODULES + "/");
const { McapIndexedReader } = require("@mcap/core");
const { FileHandleReadable } = require("@mcap/nodejs");
const { loadDecompressHandlers, protobufFromBinaryDescriptor } = require("@mcap/support");

const [file] = process.argv.slice(2);
const fh = await open(file, "r");
const reader = await McapIndexedReader.Initialize({
  readable: new FileHandleReadable(fh), decompressHandlers: await loadDecompressHandlers() });
const types = new Map();
const out = { profile: reader.header.profile, channels: [], messages: [] };
const counts = new Map();
for await (const m of reader.readMessages()) {
  counts.set(m.channelId, (counts.get(m.channelId) ?? 0) + 1);
  const ch = reader.channelsById.get(m.channelId);
  const schema = reader.schemasById.get(ch.schemaId);
  if (schema?.encoding !== "protobuf") continue;
  if (!types.has(schema.id)) {
    types.set(schema.id, protobufFromBinaryDescriptor(schema.data).lookupType(schema.name));
  }
  const T = types.get(schema.id);
  out.messages.push({ topic: ch.topic, logTime: m.logTime.toString(),
                      msg: T.toObject(T.decode(m.data), { longs: Number, defaults: true }) });
}
for (const [id, ch] of reader.channelsById) {
  const s = reader.schemasById.get(ch.schemaId);
  out.channels.push({ topic: ch.topic, messageEncoding: ch.messageEncoding, schemaName: s?.name,
                      schemaEncoding: s?.encoding, count: counts.get(id) ?? 0 });
}
out.statisticsMessageCount = Number(reader.statistics?.messageCount ?? -1);
await fh.close();
console.log(JSON.stringify(out));
