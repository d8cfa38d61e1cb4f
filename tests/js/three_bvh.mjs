// Load a BVH with three.js BVHLoader, sample its clip with an AnimationMixer
// and print every joint's world position at the given times as JSON:
// {"positions": {jointName: [[x,y,z] per time]}} (BVH units).
// usage: node tests/js/three_bvh.mjs FILE T0,T1,...
import fs from 'node:fs';
import * as THREE from 'three';
import { BVHLoader } from 'three/examples/jsm/loaders/BVHLoader.js';

const [file, timesArg] = process.argv.slice(2);
const times = timesArg.split(',').map(Number);
const result = new BVHLoader().parse(fs.readFileSync(file, 'utf8'));
const root = result.skeleton.bones[0];
const group = new THREE.Group();
group.add(root);
const mixer = new THREE.AnimationMixer(root);
const action = mixer.clipAction(result.clip);
action.setLoop(THREE.LoopOnce, 1);
action.clampWhenFinished = true;
action.play();
const bones = result.skeleton.bones.filter((b) => b.name !== 'ENDSITE');
const out = { duration: result.clip.duration, positions: {} };
for (const b of bones) out.positions[b.name] = [];
const v = new THREE.Vector3();
for (const t of times) {
  mixer.setTime(t);
  group.updateMatrixWorld(true);
  for (const b of bones) { b.getWorldPosition(v); out.positions[b.name].push([v.x, v.y, v.z]); }
}
process.stdout.write(JSON.stringify(out));
