// Validate a glTF/GLB with the Khronos glTF-Validator; print its report as JSON.
// usage: node tests/js/validate.mjs FILE
import fs from 'node:fs';
import path from 'node:path';
import validator from 'gltf-validator';

const file = process.argv[2];
const data = new Uint8Array(fs.readFileSync(file));
const dir = path.dirname(path.resolve(file));
const report = await validator.validateBytes(data, {
  uri: path.basename(file),
  maxIssues: 200,
  externalResourceFunction: (uri) => new Promise((resolve, reject) => {
    fs.readFile(path.join(dir, decodeURIComponent(uri)), (err, buf) =>
      err ? reject(err.toString()) : resolve(new Uint8Array(buf)));
  }),
});
process.stdout.write(JSON.stringify(report));
