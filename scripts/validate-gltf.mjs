#!/usr/bin/env node
// Validates glTF 2.0 files with the Khronos glTF-Validator (npm package `gltf-validator`).
// Usage: node scripts/validate-gltf.mjs FILE.glb|FILE.gltf …
// Prints the issues; exits 1 when any file has an error (warnings and infos are reported only),
// 2 on usage problems. The package is looked up next to this repository in .ci/node
// (`npm install --prefix .ci/node`) or wherever Node's resolution finds it.
import { readFile } from 'node:fs/promises';
import { createRequire } from 'node:module';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
let validator;
for (const base of [path.join(here, '..', '.ci', 'node', 'package.json'), import.meta.url]) {
  try {
    validator = createRequire(base)('gltf-validator');
    break;
  } catch { /* try the next place */ }
}
if (!validator) {
  console.error('gltf-validator not found: run `npm install --prefix .ci/node --no-audit --no-fund`');
  process.exit(2);
}
const files = process.argv.slice(2);
if (files.length === 0) {
  console.error('usage: node scripts/validate-gltf.mjs FILE.glb|FILE.gltf …');
  process.exit(2);
}
let failed = false;
for (const file of files) {
  let report;
  try {
    const bytes = new Uint8Array(await readFile(file));
    report = await validator.validateBytes(bytes, {
      uri: file,
      maxIssues: 0,
      externalResourceFunction: (uri) =>
        readFile(path.resolve(path.dirname(file), decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
    });
  } catch (e) {
    console.error(`${file}: validator failed: ${e}`);
    failed = true;
    continue;
  }
  const i = report.issues;
  console.log(`${file}: ${i.numErrors} errors, ${i.numWarnings} warnings, ${i.numInfos} infos, ${i.numHints} hints`);
  for (const m of i.messages) {
    const sev = ['error', 'warning', 'info', 'hint'][m.severity] ?? m.severity;
    console.log(`  ${sev} ${m.code} ${m.pointer ?? ''}: ${m.message}`);
  }
  if (i.numErrors > 0) failed = true;
}
process.exit(failed ? 1 : 0);
