// Opens cleartrace recordings with the official TypeScript MCAP reader
// (McapIndexedReader from @mcap/core, with @mcap/nodejs and @mcap/support)
// and validates every Foxglove message against the @foxglove/schemas JSON
// Schemas; decodes the protobuf trajectory of format 1.2 with protobufjs from
// the descriptor set in the file, as Foxglove does. Prints one JSON line per
// file; exits 1 on the first failure.
//
// usage: node check_episode.mjs FILE.mcap...

import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers, protobufFromBinaryDescriptor } from "@mcap/support";
import { createRequire } from "node:module";
const foxglove = createRequire(import.meta.url)("@foxglove/schemas/jsonschema");
import AjvModule from "ajv";
const Ajv = AjvModule.default ?? AjvModule;

const ajv = new Ajv({ allErrors: true, strict: false });
const validators = {};
function validatorFor(schemaName) {
  const key = schemaName.replace(/^foxglove\./, "");
  if (!(key in validators)) {
    const schema = foxglove[key];
    if (!schema) throw new Error(`no @foxglove/schemas JSON Schema for ${schemaName}`);
    validators[key] = ajv.compile(schema);
  }
  return validators[key];
}

const decompressHandlers = await loadDecompressHandlers();
const decoder = new TextDecoder();
for (const path of process.argv.slice(2)) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({ readable: new FileHandleReadable(handle), decompressHandlers });
    const topics = {};
    const protobufTypes = new Map();
    const trajectorySamples = [];
    let foxgloveMessages = 0;
    for await (const message of reader.readMessages()) {
      const channel = reader.channelsById.get(message.channelId);
      const schema = reader.schemasById.get(channel.schemaId);
      topics[channel.topic] = (topics[channel.topic] ?? 0) + 1;
      if (channel.messageEncoding === "protobuf") {
        if (schema.encoding !== "protobuf" || schema.name !== "cleartrace.Trajectory") {
          throw new Error(`${path}: ${channel.topic} is protobuf with schema ${schema.name} (${schema.encoding})`);
        }
        if (!protobufTypes.has(schema.id)) {
          protobufTypes.set(schema.id, protobufFromBinaryDescriptor(schema.data).lookupType(schema.name));
        }
        const t = protobufTypes.get(schema.id).toObject(protobufTypes.get(schema.id).decode(message.data), { longs: String, defaults: true });
        const n = t.t_ns.length;
        const joints = t.q_rad_count.reduce((a, b) => a + b, 0);
        if (t.q_rad_count.length !== n || t.q_rad.length !== joints || t.world_from_tcp.length !== 7 * n || t.digest.length !== n) {
          throw new Error(`${path}: trajectory message ${message.sequence} has inconsistent columns`);
        }
        trajectorySamples.push(n);
        continue;
      }
      const value = JSON.parse(decoder.decode(message.data));
      if (channel.topic === "/cleartrace/step/trajectory") trajectorySamples.push(value.samples.length);
      if (schema.name.startsWith("foxglove.")) {
        const validate = validatorFor(schema.name);
        if (!validate(value)) {
          throw new Error(`${path}: ${channel.topic} message ${message.sequence} does not match ${schema.name}: ${ajv.errorsText(validate.errors)}`);
        }
        foxgloveMessages += 1;
      }
    }
    const total = Object.values(topics).reduce((a, b) => a + b, 0);
    if (BigInt(total) !== reader.statistics.messageCount) {
      throw new Error(`${path}: read ${total} messages, statistics say ${reader.statistics.messageCount}`);
    }
    const sorted = Object.fromEntries(Object.entries(topics).sort());
    console.log(JSON.stringify({ path, messages: total, foxgloveMessages, trajectorySamples, chunks: reader.chunkIndexes.length, topics: sorted }));
  } finally {
    await handle.close();
  }
}
