// Reads one MCAP file with @mcap/core's indexed reader (as Foxglove does), decodes every message
// with protobufjs from the schema stored in the file, and prints a JSON summary on stdout.
// Usage: node read_mcap.cjs FILE.mcap
"use strict";
const fs = require("node:fs/promises");
const { McapIndexedReader } = require("@mcap/core");
const lz4 = require("lz4js");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");

async function main() {
  const file = process.argv[2];
  const fh = await fs.open(file, "r");
  const size = (await fh.stat()).size;
  const readable = {
    size: async () => BigInt(size),
    read: async (offset, length) => {
      const buf = Buffer.alloc(Number(length));
      await fh.read(buf, 0, Number(length), Number(offset));
      return new Uint8Array(buf.buffer, buf.byteOffset, buf.byteLength);
    },
  };
  const reader = await McapIndexedReader.Initialize({
    readable,
    decompressHandlers: { lz4: (data, decompressedSize) => lz4.decompress(data, Number(decompressedSize)) },
  });
  const types = new Map();
  for (const [id, schema] of reader.schemasById) {
    const fds = descriptor.FileDescriptorSet.decode(schema.data);
    const root = protobuf.Root.fromDescriptor(fds);
    types.set(id, root.lookupType(schema.name));
  }
  const topics = {};
  for (const [, ch] of reader.channelsById) {
    topics[ch.topic] = { schema: reader.schemasById.get(ch.schemaId).name, count: 0, seqs: [], first: null };
  }
  for await (const msg of reader.readMessages()) {
    const ch = reader.channelsById.get(msg.channelId);
    const t = topics[ch.topic];
    const obj = types.get(ch.schemaId).decode(msg.data);  // throws if the schema does not fit
    t.count += 1;
    if (ch.topic.startsWith("/imu/")) t.seqs.push(Number(obj.seq));
    if (t.first === null) {
      const o = types.get(ch.schemaId).toObject(obj, { longs: String, bytes: String, defaults: false });
      if (o.data) o.data = `<${msg.data.length} bytes>`;
      t.first = { logTime: msg.logTime.toString(), publishTime: msg.publishTime.toString(), value: o };
    }
  }
  const metadata = {};
  for (const idx of reader.metadataIndexes) {
    for await (const m of reader.readMetadata({ name: idx.name })) metadata[m.name] = Object.fromEntries(m.metadata);
  }
  const attachments = reader.attachmentIndexes.map((a) => a.name);
  const stats = reader.statistics ? Number(reader.statistics.messageCount) : null;
  await fh.close();
  process.stdout.write(JSON.stringify({ topics, metadata, attachments, messageCount: stats, chunks: reader.chunkIndexes.length }));
}

main().catch((err) => { process.stderr.write(String(err && err.stack || err) + "\n"); process.exit(1); });
