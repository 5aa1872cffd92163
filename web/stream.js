// A run's live stream (docs/stream.md): one WebSocket, a `start` message naming the channels,
// binary sample frames, an `end` message. The frame: 32 bytes of header (magic HILS, version,
// kind, first tick, n samples, c channels, the client's lost total), then n rows of 1 + c
// float64, little-endian, the tick first.

import { post, token } from "./api.js";

const HEADER_BYTES = 32;
const MAGIC = "HILS";

export function decodeFrame(buffer) {
  const v = new DataView(buffer);
  const magic = String.fromCharCode(v.getUint8(0), v.getUint8(1), v.getUint8(2), v.getUint8(3));
  if (magic !== MAGIC || v.getUint16(4, true) !== 1 || v.getUint16(6, true) !== 1) {
    throw new Error(`not a sample frame (magic ${magic}, version ${v.getUint16(4, true)})`);
  }
  const n = v.getUint32(16, true);
  const c = v.getUint32(20, true);
  return {
    firstTick: Number(v.getBigInt64(8, true)), n, c,
    lost: Number(v.getBigUint64(24, true)),
    rows: new Float64Array(buffer, HEADER_BYTES, n * (1 + c)),
  };
}

// Opens the stream of run `runId` for `channels` from `fromTick` every `decimation`-th tick.
// With a token, a ticket is asked first (the service needs one when bound beyond loopback,
// and checks any ticket given). handlers: start(msg), frame(frame), end(msg), error(text),
// closed(event).
export async function openStream(runId, channels, { decimation = 1, fromTick = 0 }, handlers) {
  const query = new URLSearchParams({
    channels: channels.join(","), decimation: String(decimation), from_tick: String(fromTick),
  });
  if (token()) {
    const { ticket } = await post(`/api/runs/${runId}/stream-ticket`);
    query.set("ticket", ticket);
  }
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${scheme}//${location.host}/api/runs/${runId}/stream?${query}`);
  ws.binaryType = "arraybuffer";
  ws.onmessage = (event) => {
    if (typeof event.data !== "string") {
      handlers.frame(decodeFrame(event.data));
      return;
    }
    const msg = JSON.parse(event.data);
    if (msg.type === "start") handlers.start(msg);
    else if (msg.type === "end") handlers.end(msg);
    else if (msg.type === "error") {
      handlers.error(msg.errors.map((e) => `${e.field}: ${e.reason}`).join("; "));
    }
  };
  ws.onclose = (event) => handlers.closed(event);
  return ws;
}
