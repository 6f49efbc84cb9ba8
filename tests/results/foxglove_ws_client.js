// A Foxglove WebSocket client as the Foxglove and Lichtblick apps are built: @foxglove/ws-protocol's
// FoxgloveClient over the `ws` package. It subscribes to every channel the server advertises,
// decodes every message by its channel's encoding (json) and writes one JSON line per event
// (the server's info, each channel, each message, the close) for the test to check against the
// channel's schema and the run's summary; with an older client's subprotocol it reports what the
// handshake answered.
//
//   node foxglove_ws_client.js URL SUBPROTOCOL SECONDS OUT.jsonl     (NODE_PATH: where the packages are)
"use strict";
const fs = require("fs");
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const { WebSocket } = require("ws");

const [url, subprotocol, seconds, out] = process.argv.slice(2);
const sink = fs.openSync(out, "w");
const write = (obj) => fs.writeSync(sink, JSON.stringify(obj) + "\n");
const done = (code) => {
  fs.closeSync(sink);
  process.exit(code);
};

const ws = new WebSocket(url, [subprotocol]);
ws.on("unexpected-response", (_req, res) => {
  // the server refused the handshake (an older client's subprotocol): say how, and stop
  write({ handshake: res.statusCode, protocol: subprotocol });
  done(0);
});
const client = new FoxgloveClient({ ws });
const channels = new Map(); // subscription id -> channel
const decoder = new TextDecoder();

client.on("open", () => write({ open: ws.protocol }));
client.on("serverInfo", (info) => write({ serverInfo: info }));
client.on("advertise", (advertised) => {
  for (const channel of advertised) {
    write({ channel });
    channels.set(client.subscribe(channel.id), channel);
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const channel = channels.get(subscriptionId);
  if (channel === undefined) {
    write({ error: `a message for subscription ${subscriptionId}, which this client never made` });
    return;
  }
  let message;
  try {
    if (channel.encoding !== "json") throw new Error(`encoding ${channel.encoding}`);
    message = JSON.parse(decoder.decode(data));
  } catch (error) {
    write({ error: `${channel.topic}: ${error}` });
    return;
  }
  write({ topic: channel.topic, timestamp: timestamp.toString(), message });
});
client.on("error", (error) => write({ error: String(error && error.message ? error.message : error) }));
client.on("close", (event) => {
  write({ close: event.code });
  done(0);
});
setTimeout(() => {
  write({ timeout: Number(seconds) });
  done(3);
}, Number(seconds) * 1000);
