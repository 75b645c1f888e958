// Serves firmware_protocol/firmware/host_tools/sim_core.py from the MicroPython WebAssembly VM
// for the simulated MCU's `micropython` engine; usage: node micropython_core.mjs < requests.
// The first stdin line is a JSON object {module name: source}; every further line is a
// request for sim_core.serve_line, answered by one line on stdout.
import { createInterface } from "node:readline";
import { loadMicroPython } from "@micropython/micropython-webassembly-pyscript";

let output = "";
const mp = await loadMicroPython({ stdout: (line) => { output += line + "\n"; } });
const lines = createInterface({ input: process.stdin, terminal: false });
let loaded = false;
for await (const line of lines) {
  if (!loaded) {
    mp.FS.mkdir("/fw");
    for (const [name, source] of Object.entries(JSON.parse(line))) {
      mp.FS.writeFile(`/fw/${name}.py`, source);
    }
    mp.runPython("import sys\nsys.path.insert(0, '/fw')\nimport sim_core\n");
    loaded = true;
    process.stdout.write("ready\n");
    continue;
  }
  mp.FS.writeFile("/request.json", line);
  output = "";
  mp.runPython("with open('/request.json') as f:\n    print(sim_core.serve_line(f.read()))\n");
  process.stdout.write(output);
}
