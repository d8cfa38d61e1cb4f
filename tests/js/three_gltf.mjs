// Load a glTF/GLB with three.js GLTFLoader (no browser), play one animation
// with an AnimationMixer and print the world positions of every node at the
// given times as JSON: {"names": {...}, "positions": {nodeIndex: [[x,y,z] per time]}}.
// usage: node tests/js/three_gltf.mjs FILE ANIMATION_NAME T0,T1,...
import fs from 'node:fs';
import path from 'node:path';
import * as THREE from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';

// three's FileLoader reports progress with the DOM's ProgressEvent
globalThis.ProgressEvent ??= class { constructor(type, init = {}) { this.type = type; Object.assign(this, init); } };

const [file, animName, timesArg] = process.argv.slice(2);
const times = timesArg.split(',').map(Number);
let data;
if (file.toLowerCase().endsWith('.glb')) {
  const b = fs.readFileSync(file);
  data = b.buffer.slice(b.byteOffset, b.byteOffset + b.byteLength);
} else {
  // inline external buffers as data URIs (Node's fetch has no file://)
  const tree = JSON.parse(fs.readFileSync(file, 'utf8'));
  for (const buf of tree.buffers || []) {
    if (buf.uri && !buf.uri.startsWith('data:')) {
      const bin = fs.readFileSync(path.join(path.dirname(file), decodeURIComponent(buf.uri)));
      buf.uri = 'data:application/octet-stream;base64,' + bin.toString('base64');
    }
  }
  data = JSON.stringify(tree);
}
const gltf = await new Promise((resolve, reject) =>
  new GLTFLoader().parse(data, '', resolve, reject));
const clip = gltf.animations.find((a) => a.name === animName);
if (!clip) {
  console.error(`no animation named ${animName}; have ${gltf.animations.map((a) => a.name)}`);
  process.exit(2);
}
const mixer = new THREE.AnimationMixer(gltf.scene);
const action = mixer.clipAction(clip);
action.setLoop(THREE.LoopOnce, 1);
action.clampWhenFinished = true;
action.play();
const nodes = [];
gltf.scene.traverse((o) => {
  const a = gltf.parser.associations.get(o);
  if (a && a.nodes !== undefined) nodes.push([a.nodes, o]);
});
const out = { duration: clip.duration, names: {}, positions: {} };
for (const [i, o] of nodes) { out.names[i] = o.name; out.positions[i] = []; }
const v = new THREE.Vector3();
for (const t of times) {
  mixer.setTime(t);
  gltf.scene.updateMatrixWorld(true);
  for (const [i, o] of nodes) {
    o.getWorldPosition(v);
    out.positions[i].push([v.x, v.y, v.z]);
  }
}
process.stdout.write(JSON.stringify(out));
