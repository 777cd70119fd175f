// Runs the Khronos glTF validator (npm package gltf-validator) on glTF/GLB files.
//
//   node tests/validate_gltf.mjs --modules DIR FILE [FILE ...]
//
// DIR is the npm prefix the package was installed into (DIR/node_modules/gltf-validator).  A FILE
// of "-" reads the asset from stdin.  Prints one JSON array with the validator's report for each
// file, in order, on stdout; exits 0 when the reports were produced (whatever they say), 2 on a
// usage or loading error (message on stderr).
import fs from "node:fs";
import path from "node:path";
import { createRequire } from "node:module";

function fail(message) {
  process.stderr.write(`validate_gltf: ${message}\n`);
  process.exit(2);
}

const args = process.argv.slice(2);
let modules = null;
const files = [];
for (let i = 0; i < args.length; i++) {
  if (args[i] === "--modules") {
    modules = args[++i];
  } else {
    files.push(args[i]);
  }
}
if (!modules || files.length === 0) {
  fail("usage: node validate_gltf.mjs --modules DIR FILE [FILE ...]");
}

let validator;
try {
  validator = createRequire(path.join(path.resolve(modules), "package.json"))("gltf-validator");
} catch (e) {
  fail(`cannot load gltf-validator from ${modules}: ${e.message}`);
}

const reports = [];
for (const file of files) {
  let data;
  try {
    data = file === "-" ? fs.readFileSync(0) : fs.readFileSync(file);
  } catch (e) {
    fail(`cannot read ${file}: ${e.message}`);
  }
  const dir = file === "-" ? process.cwd() : path.dirname(path.resolve(file));
  try {
    const report = await validator.validateBytes(new Uint8Array(data), {
      uri: file === "-" ? "stdin" : path.basename(file),
      maxIssues: 0,
      writeTimestamp: false,
      externalResourceFunction: (uri) =>
        new Promise((resolve, reject) => {
          fs.readFile(path.resolve(dir, decodeURIComponent(uri)), (err, bytes) =>
            err ? reject(err.toString()) : resolve(new Uint8Array(bytes)));
        }),
    });
    reports.push(report);
  } catch (e) {
    // The validator rejects when it cannot even detect a glTF or GLB: report that as an error.
    reports.push({
      uri: file,
      issues: {
        numErrors: 1, numWarnings: 0, numInfos: 0, numHints: 0,
        messages: [{ code: "VALIDATOR_REJECTED", message: String(e), severity: 0 }],
        truncated: false,
      },
    });
  }
}
process.stdout.write(JSON.stringify(reports));
process.stdout.write("\n");
