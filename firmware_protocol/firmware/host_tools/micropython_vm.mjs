// Runs firmware_driver.py (and sim_core.py, beside this file) in the MicroPython WebAssembly VM with the firmware's
// pure modules; usage: node micropython_vm.mjs FIRMWARE_DIR FUNCTION < input.json
// prints the JSON result of firmware_driver.FUNCTION(input).
import { readFileSync, readdirSync } from "node:fs";
import { join, dirname } from "node:path";
import { fileURLToPath } from "node:url";
import { loadMicroPython } from "@micropython/micropython-webassembly-pyscript";

const [firmwareDir, functionName] = process.argv.slice(2);
const here = dirname(fileURLToPath(import.meta.url));
const hardwareModules = new Set(["hal_rp2.py", "main.py"]);
let output = "";
const mp = await loadMicroPython({ stdout: (line) => { output += line + "\n"; } });
mp.FS.mkdir("/fw");
for (const name of readdirSync(firmwareDir)) {
  if (name.endsWith(".py") && !hardwareModules.has(name)) {
    mp.FS.writeFile(join("/fw", name), readFileSync(join(firmwareDir, name)));
  }
}
for (const name of ["firmware_driver.py", "sim_core.py"]) {
  mp.FS.writeFile(join("/fw", name), readFileSync(join(here, name)));
}
mp.FS.writeFile("/input.json", readFileSync(0));
mp.runPython(
  "import sys, json\n" +
  "sys.path.insert(0, '/fw')\n" +
  "import firmware_driver\n" +
  "with open('/input.json') as f:\n" +
  "    data = json.load(f)\n" +
  `print(json.dumps(firmware_driver.${functionName}(data)))\n`,
);
process.stdout.write(output);
