// Load GLB files with three.js's own GLTFLoader in Node; print what it found, one JSON line each.
import { readFileSync } from "node:fs";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";

const loader = new GLTFLoader();
for (const path of process.argv.slice(2)) {
  const data = readFileSync(path);
  const buffer = data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength);
  const gltf = await loader.parseAsync(buffer, "");
  const clips = gltf.animations.map((a) => ({
    name: a.name, duration: a.duration, tracks: a.tracks.map((t) => t.name),
  }));
  const bones = [];
  gltf.scene.traverse((o) => { if (o.isBone) bones.push(o.name); });
  let skinned = 0;
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh) skinned += 1; });
  console.log(JSON.stringify({ path, clips, bones, skinned }));
}
