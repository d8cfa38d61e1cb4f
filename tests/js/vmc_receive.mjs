// A VMC receiver that is not mocap7's code: osc.js's UDPPort (npm `osc`) on
// 127.0.0.1 decodes what arrives. Prints "PORT n" (the port the OS gave it)
// as its first line, then, once COUNT /VMC/Ext/T messages have arrived (or
// after TIMEOUT_MS), the decoded packets as JSON:
// {"packets": [{"timeTag": {"raw": [s, f]}, "packets": [{"address": ..., "args": [{"type": "f", "value": 1.0}, ...]}]}],
//  "errors": [...]}
// usage: node tests/js/vmc_receive.mjs COUNT [TIMEOUT_MS]
import osc from 'osc';

const count = Number(process.argv[2] || 1);
const timeoutMs = Number(process.argv[3] || 10000);
const packets = [];
const errors = [];
let seen = 0;
let done = false;

const port = new osc.UDPPort({ localAddress: '127.0.0.1', localPort: 0, metadata: true });

function finish() {
  if (done) return;
  done = true;
  process.stdout.write(JSON.stringify({ packets, errors }) + '\n', () => {
    port.close();
    process.exit(0);
  });
}

port.on('ready', () => {
  process.stdout.write(`PORT ${port.socket.address().port}\n`);
  setTimeout(finish, timeoutMs);
});
port.on('osc', (packet) => {
  packets.push(packet);
  const msgs = packet.packets || [packet];
  for (const m of msgs) if (m.address === '/VMC/Ext/T') seen += 1;
  if (seen >= count) finish();
});
port.on('error', (err) => errors.push(String(err && err.message ? err.message : err)));
port.open();
