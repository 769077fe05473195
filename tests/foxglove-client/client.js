// Foxglove's own protocol library against the live view, as its example uses it: FoxgloveClient over the
// `ws` package, offering the library's own subprotocol (foxglove.websocket.v1). It lists the channels,
// subscribes to one topic and decodes its CDR messages with @foxglove/rosmsg2-serialization from the
// schema text the channel advertises.
//
//   node client.js URL TOPIC SECONDS
//
// Prints one JSON line per event: {"event":"open","protocol":...}, {"event":"advertise","topics":[...]},
// {"event":"error","message":...} (the client goes on, as the library does), and at the end
// {"event":"done","messages":N,"decoded":N,"first":{...}}.
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const { WebSocket } = require("ws");
const { parse } = require("@foxglove/rosmsg");
const { MessageReader } = require("@foxglove/rosmsg2-serialization");

const [url, topic, seconds] = process.argv.slice(2);
const say = (event) => process.stdout.write(JSON.stringify(event) + "\n");
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const topics = new Set();
let reader = null;
let subscription = null;
let messages = 0;
let decoded = 0;
let first = null;

client.on("open", () => say({ event: "open", protocol: ws.protocol }));
client.on("error", (error) => say({ event: "error", message: String(error && error.message) }));
client.on("advertise", (channels) => {
  for (const channel of channels) {
    topics.add(channel.topic);
    if (channel.topic === topic && subscription === null) {
      reader = new MessageReader(parse(channel.schema, { ros2: true }));
      subscription = client.subscribe(channel.id);
    }
  }
  say({ event: "advertise", topics: [...topics].sort() });
});
client.on("message", ({ subscriptionId, data }) => {
  if (subscriptionId !== subscription) return;
  messages += 1;
  const message = reader.readMessage(data);
  if (message.position && message.position.length > 0) decoded += 1;
  if (first === null) first = { name: message.name, position: Array.from(message.position) };
});
client.on("close", (event) => say({ event: "close", code: event.code }));

setTimeout(() => {
  say({ event: "done", messages, decoded, first });
  client.close();
  process.exit(0);
}, Number(seconds) * 1000);
