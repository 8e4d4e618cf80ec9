// Opens cleartrace recordings with the official TypeScript MCAP reader
// (McapIndexedReader from @mcap/core, with @mcap/nodejs and @mcap/support)
// and validates every Foxglove message against the @foxglove/schemas JSON
// Schemas. Prints one JSON line per file; exits 1 on the first failure.
//
// usage: node check_episode.mjs FILE.mcap...

import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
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
    let foxgloveMessages = 0;
    for await (const message of reader.readMessages()) {
      const channel = reader.channelsById.get(message.channelId);
      const schema = reader.schemasById.get(channel.schemaId);
      topics[channel.topic] = (topics[channel.topic] ?? 0) + 1;
      const value = JSON.parse(decoder.decode(message.data));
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
    console.log(JSON.stringify({ path, messages: total, foxgloveMessages, chunks: reader.chunkIndexes.length, topics: sorted }));
  } finally {
    await handle.close();
  }
}
