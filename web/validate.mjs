// Validate GLB files with the Khronos glTF validator; print one JSON report line per file.
import { readFileSync } from "node:fs";
import validator from "gltf-validator";

let failed = false;
for (const path of process.argv.slice(2)) {
  const report = await validator.validateBytes(new Uint8Array(readFileSync(path)), { maxIssues: 100 });
  const { numErrors, numWarnings, numInfos, messages } = report.issues;
  console.log(JSON.stringify({ path, numErrors, numWarnings, numInfos, messages: messages.slice(0, 10) }));
  if (numErrors || numWarnings) failed = true;
}
process.exit(failed ? 1 : 0);
