// Reads an MCAP file with @mcap/core, the library Foxglove reads MCAP with,
// and prints what it found as one JSON document (tests/test_recording.py
// compares it with the Python library's reading).
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";

const handle = await open(process.argv[2], "r");
const reader = await McapIndexedReader.Initialize({
  readable: new FileHandleReadable(handle),
  decompressHandlers: await loadDecompressHandlers(),
});
const decoder = new TextDecoder();
const channels = {};
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  channels[ch.topic] = {
    id,
    messageEncoding: ch.messageEncoding,
    schemaName: schema ? schema.name : null,
    schemaEncoding: schema ? schema.encoding : null,
    schema: schema ? JSON.parse(decoder.decode(schema.data)) : null,
    metadata: Object.fromEntries(ch.metadata),
    messages: 0,
    sequences: [],
  };
}
const byId = Object.fromEntries(Object.values(channels).map((c) => [c.id, c]));
let last = -1n;
let ordered = true;
for await (const m of reader.readMessages()) {
  const c = byId[m.channelId];
  JSON.parse(decoder.decode(m.data)); // every message is JSON
  c.messages += 1;
  c.sequences.push(m.sequence);
  if (m.logTime < last) ordered = false;
  last = m.logTime;
}
await handle.close();
console.log(JSON.stringify({ profile: reader.header.profile, library: reader.header.library, ordered, channels }));
