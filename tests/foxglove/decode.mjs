// Decode every message of an MCAP bag with Foxglove's own TypeScript stack, the code the
// Foxglove app reads ROS 2 bags with: @mcap/core's indexed reader with @mcap/support's
// decompressors (zstd, lz4), @foxglove/rosmsg's parser of the `ros2msg` schema text and
// @foxglove/rosmsg2-serialization's CDR MessageReader.
//
// Usage: node decode.mjs BAG.mcap > decoded.json
// Prints one JSON object: {"topics": {"/name": {"schema", "encoding", "messages": [...]}}}, each
// message {"log_time_ns", "data"} with `data` in a canonical form (see canonical()) that
// tests/test_foxglove_decode.py also builds from rosbags and mcap-ros2-support. Exit status 1
// with one line on stderr when a schema does not parse or a message does not decode.

import { open } from "node:fs/promises";
import { createHash } from "node:crypto";

import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";
import { parse } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";

// Numeric arrays longer than this are compared by a hash of their values as float64.
const MAX_LISTED = 64;

// A number as JSON can carry it: non-finite values as the strings "NaN", "Infinity", ...;
// an integer beyond float64's exact range (an int64 such as a time in ns) as its decimal string.
function canonicalNumber(value) {
  if (typeof value === "bigint" && !Number.isSafeInteger(Number(value))) {
    return value.toString();
  }
  const number = Number(value);
  return Number.isFinite(number) ? number : String(number);
}

// Short arrays as lists; longer ones as their length and the sha256 of their values as
// little-endian float64 (every NaN as the quiet NaN 0x7ff8000000000000).
function canonicalArray(values) {
  const numbers = Array.from(values, (v) => Number(v));
  if (numbers.length <= MAX_LISTED) {
    return numbers.map(canonicalNumber);
  }
  const view = new DataView(new ArrayBuffer(8 * numbers.length));
  numbers.forEach((v, i) => {
    if (Number.isNaN(v)) {
      view.setUint32(8 * i, 0, true);
      view.setUint32(8 * i + 4, 0x7ff80000, true);
    } else {
      view.setFloat64(8 * i, v, true);
    }
  });
  const bytes = new Uint8Array(view.buffer);
  return { n: numbers.length, f64_sha256: createHash("sha256").update(bytes).digest("hex") };
}

// Decoded message -> plain JSON: typed arrays and arrays of numbers as canonicalArray, numbers
// and bigints as canonicalNumber, nested messages as objects, arrays of messages as lists.
function canonical(value) {
  if (ArrayBuffer.isView(value)) {
    return canonicalArray(value);
  }
  if (Array.isArray(value)) {
    if (value.length > 0 && value.every((v) => typeof v === "number" || typeof v === "bigint")) {
      return canonicalArray(value);
    }
    return value.map(canonical);
  }
  if (typeof value === "bigint" || typeof value === "number") {
    return canonicalNumber(value);
  }
  if (value !== null && typeof value === "object") {
    const out = {};
    for (const [key, item] of Object.entries(value)) {
      out[key] = canonical(item);
    }
    return out;
  }
  return value;
}

class FileReadable {
  constructor(handle, size) {
    this.handle = handle;
    this.fileSize = size;
  }
  async size() {
    return BigInt(this.fileSize);
  }
  async read(offset, length) {
    const buffer = new Uint8Array(Number(length));
    const { bytesRead } = await this.handle.read(buffer, 0, buffer.length, Number(offset));
    if (bytesRead !== buffer.length) {
      throw new Error(`short read at ${offset}: ${bytesRead} of ${length} bytes`);
    }
    return buffer;
  }
}

async function main() {
  const path = process.argv[2];
  if (!path) {
    throw new Error("usage: node decode.mjs BAG.mcap");
  }
  const handle = await open(path, "r");
  try {
    const { size } = await handle.stat();
    const reader = await McapIndexedReader.Initialize({
      readable: new FileReadable(handle, size),
      decompressHandlers: await loadDecompressHandlers(),
    });
    const readers = new Map(); // channel id -> MessageReader
    const topics = {};
    for (const [id, channel] of reader.channelsById) {
      const schema = reader.schemasById.get(channel.schemaId);
      if (!schema || schema.encoding !== "ros2msg" || channel.messageEncoding !== "cdr") {
        throw new Error(`${channel.topic}: not a ros2msg/cdr channel`);
      }
      let definitions;
      try {
        definitions = parse(new TextDecoder().decode(schema.data), { ros2: true });
      } catch (error) {
        throw new Error(`${channel.topic}: schema ${schema.name}: ${error.message}`);
      }
      readers.set(id, new MessageReader(definitions));
      topics[channel.topic] = { schema: schema.name, encoding: channel.messageEncoding,
                                messages: [] };
    }
    for await (const message of reader.readMessages()) {
      const channel = reader.channelsById.get(message.channelId);
      let decoded;
      try {
        decoded = readers.get(message.channelId).readMessage(message.data);
      } catch (error) {
        throw new Error(`${channel.topic}: message at ${message.logTime}: ${error.message}`);
      }
      topics[channel.topic].messages.push({ log_time_ns: message.logTime.toString(),
                                            data: canonical(decoded) });
    }
    process.stdout.write(JSON.stringify({ topics }));
  } finally {
    await handle.close();
  }
}

main().catch((error) => {
  process.stderr.write(`foxglove decode: ${error.message}\n`);
  process.exit(1);
});
