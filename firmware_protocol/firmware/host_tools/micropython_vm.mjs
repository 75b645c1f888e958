// Runs firmware_driver.py (and sim_core.py, rp2_contract.py, beside this file) in the MicroPython WebAssembly VM
// with the firmware's modules; usage: node micropython_vm.mjs FIRMWARE_DIR [MODULE.]FUNCTION < input.json
// prints the JSON result of MODULE.FUNCTION(input) (MODULE: firmware_driver unless named). hal_rp2.py and
// main.py are only imported by rp2_contract, which models the machine and rp2 modules they need.
import { readFileSync, readdirSync } from "node:fs";
import { join, dirname } from "node:path";
import { fileURLToPath } from "node:url";
import { loadMicroPython } from "@micropython/micropython-webassembly-pyscript";

const [firmwareDir, target] = process.argv.slice(2);
const [moduleName, functionName] = target.includes(".") ? target.split(".") : ["firmware_driver", target];
const here = dirname(fileURLToPath(import.meta.url));
let output = "";
const mp = await loadMicroPython({ stdout: (line) => { output += line + "\n"; } });
mp.FS.mkdir("/fw");
for (const name of readdirSync(firmwareDir)) {
  if (name.endsWith(".py")) {
    mp.FS.writeFile(join("/fw", name), readFileSync(join(firmwareDir, name)));
  }
}
for (const name of ["firmware_driver.py", "sim_core.py", "rp2_contract.py"]) {
  mp.FS.writeFile(join("/fw", name), readFileSync(join(here, name)));
}
mp.FS.writeFile("/input.json", readFileSync(0));
try {
  mp.runPython(
    "import sys, json\n" +
    "sys.path.insert(0, '/fw')\n" +
    `import ${moduleName}\n` +
    "with open('/input.json') as f:\n" +
    "    data = json.load(f)\n" +
    `print(json.dumps(${moduleName}.${functionName}(data)))\n`,
  );
} catch (error) {
  process.stderr.write(`${error}\n`); // the Python traceback, without node's source dump
  process.exit(1);
}
process.stdout.write(output);
