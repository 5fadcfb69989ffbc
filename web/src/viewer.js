// MimicGrasp web viewer: ask the service for a grasp (GLB and JSON) of any object form (the
// paper's, a sized primitive in any orientation, or an uploaded mesh: file picker or drop),
// play it with the reference as a ghost, explain its metrics, offer both files for download.
import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import * as SkeletonUtils from "three/examples/jsm/utils/SkeletonUtils.js";

const $ = (id) => document.getElementById(id);
const canvas = $("view");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
renderer.shadowMap.enabled = true;
renderer.shadowMap.type = THREE.PCFSoftShadowMap;
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xf2f2ee);
const camera = new THREE.PerspectiveCamera(40, 1, 0.01, 10);
const controls = new OrbitControls(camera, canvas);
scene.add(new THREE.HemisphereLight(0xffffff, 0x888877, 1.8));
const sun = new THREE.DirectionalLight(0xffffff, 1.8);
sun.position.set(0.3, 0.8, 0.25);
sun.castShadow = true;
sun.shadow.mapSize.set(2048, 2048);
sun.shadow.bias = -0.0004; // no self-shadowing stripes on curved surfaces
sun.shadow.normalBias = 0.002;
Object.assign(sun.shadow.camera, { left: -0.35, right: 0.35, top: 0.35, bottom: -0.35, near: 0.1, far: 2 });
scene.add(sun);

// glTF is Y up; the hand reaches along -Z (the simulation's +Y) and a right hand's thumb is on -X.
const VIEWS = {
  front: [0.0, 0.12, -0.42],
  thumb: [-0.42, 0.14, -0.02],
  top: [0.0, 0.48, 0.001],
};
const METRICS = [
  ["sim", "Sim (naturalness)", (v) => `${(100 * v).toFixed(1)} %`,
    "How closely the fingers follow the natural reference motion (eq. 15). Higher is better; 100 % is the reference."],
  ["eta", "eta (centroid offset)", (v) => `${(100 * v).toFixed(1)} %`,
    "Distance of the fingertips' centroid from the object's centre, over the object's size (eq. 16). Lower is better."],
  ["hold_success", "hold success", (v) => (v ? "yes" : "no"), "The object is still held after the lift. Yes is good."],
  ["slip_mm", "slip", (v) => `${v.toFixed(1)} mm`, "How far the object slides in the hand while lifted. Lower is better."],
  ["max_penetration_mm", "max penetration", (v) => `${v.toFixed(1)} mm`,
    "Deepest overlap of hand and object. Under 1 mm is good."],
  ["contact_time", "all fingertips touch at", (v) => (v === null ? "never" : `${v.toFixed(2)} s`),
    "First moment all five fingertips touch. Earlier is better; never means some fingers stay off."],
];

let mixer = null;
let action = null;
let current = null;
let ghost = null;
const clock = new THREE.Clock();
const loader = new GLTFLoader();
const status = $("status");
const urls = { glb: null, json: null };

function resize() {
  const { clientWidth: w, clientHeight: h } = canvas;
  renderer.setSize(w, h, false);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
}
window.addEventListener("resize", resize);

function parseFingerScale(text) {
  const t = text.trim();
  if (t.startsWith("[")) return JSON.parse(t);
  return Number(t);
}

function showMetrics(m) {
  $("metrics").innerHTML = METRICS.map(
    ([key, label, fmt, help]) => `<tr title="${help}"><th>${label}<small>${help}</small></th><td>${fmt(m[key])}</td></tr>`,
  ).join("");
}

function setView(name) {
  const [x, y, z] = VIEWS[name];
  const side = $("side").value === "left" ? -1 : 1;
  camera.position.set(controls.target.x + side * x, controls.target.y + y, controls.target.z + z);
  controls.update();
  document.body.dataset.view = name;
}

function offer(kind, blob) {
  if (urls[kind]) URL.revokeObjectURL(urls[kind]);
  urls[kind] = URL.createObjectURL(blob);
  const link = $(`dl-${kind}`);
  link.href = urls[kind];
  link.removeAttribute("aria-disabled");
}

// The reference's finger rotations, for the ghost: R = Rz(abd) Rx(flex) after each bone's
// zero-angle rotation (the GLB's first track value over the JSON's first joint rotation).
const X = new THREE.Vector3(1, 0, 0);
const Z = new THREE.Vector3(0, 0, 1);
function referencePose(json, bones, tracks, left) {
  const zero = json.joint_names.map((name, k) => {
    const q = json.frames.joint_quat[0][k];
    const first = new THREE.Quaternion().fromArray(tracks[k].values, 0);
    return first.multiply(new THREE.Quaternion(q[0], q[1], q[2], q[3]).invert());
  });
  const col = (name) => json.dof_names.indexOf(name);
  return (t) => {
    const ref = json.reference;
    const i = Math.min(ref.dof.length - 1, Math.max(0, Math.round(t * json.fps)));
    json.joint_names.forEach((name, k) => {
      const abd = col(`${name}_abd`) >= 0 ? ref.dof[i][col(`${name}_abd`)] : 0;
      const q = new THREE.Quaternion().setFromAxisAngle(Z, abd);
      q.multiply(new THREE.Quaternion().setFromAxisAngle(X, ref.dof[i][col(`${name}_flex`)]));
      if (left) q.set(q.x, -q.y, -q.z, q.w);
      bones[k].quaternion.copy(zero[k]).multiply(q);
    });
  };
}

function makeGhost(gltf, json, left) {
  const copy = SkeletonUtils.clone(gltf.scene);
  copy.traverse((o) => {
    if (o.isMesh && !o.isSkinnedMesh) o.visible = false;
    if (o.isSkinnedMesh) {
      o.castShadow = false;
      // Pushed back in depth: where it coincides with the hand, the hand shows.
      o.material = new THREE.MeshStandardMaterial({
        color: 0x6f8fd0, transparent: true, opacity: 0.35, depthWrite: false,
        polygonOffset: true, polygonOffsetFactor: 4, polygonOffsetUnits: 4,
      });
    }
  });
  const order = gltf.parser.json.extras.joint_order;
  const bones = order.map((name) => copy.getObjectByName(name));
  const clip = gltf.animations[0];
  const tracks = order.map((name) => clip.tracks.find((tr) => tr.name === `${name}.quaternion`));
  const ghostMixer = new THREE.AnimationMixer(copy);
  const ghostAction = ghostMixer.clipAction(clip);
  ghostAction.play();
  return { root: copy, mixer: ghostMixer, action: ghostAction, pose: referencePose(json, bones, tracks, left) };
}

// The form each choice of #shape uses (docs/API.md "Objects"), and the inputs it shows.
const FORMS = {
  sphere: ["paper"], cube: ["paper"], cylinder: ["paper"],
  box: ["size"], ellipsoid: ["size"], "sphere-r": ["radius"], "cylinder-rh": ["radius", "height"],
  capsule: ["radius", "height"], mesh: ["mesh"],
};
// POST /objects' media types, by file suffix.
const MESH_TYPES = { glb: "model/gltf-binary", obj: "model/obj", stl: "model/stl" };
let meshId = null;

function showForm() {
  const shown = FORMS[$("shape").value];
  for (const el of document.querySelectorAll("[data-for]")) el.hidden = !shown.includes(el.dataset.for);
  if (shown.includes("height")) $("radius").closest("[data-for=radius]").hidden = false;
}

// A turn of angle degrees about a world axis, as the unit quaternion [x, y, z, w]; null for none.
function orientation() {
  const degrees = Number($("orient-angle").value);
  if (!degrees) return null;
  const half = (degrees * Math.PI) / 360;
  const q = [0, 0, 0, Math.cos(half)];
  q["xyz".indexOf($("orient-axis").value)] = Math.sin(half);
  return q;
}

function objectOf() {
  const choice = $("shape").value;
  const form = FORMS[choice];
  let object;
  if (form.includes("paper")) object = { shape: choice, scale: Number($("scale").value) };
  else if (form.includes("mesh")) {
    if (!meshId) throw new Error("choose a GLB, OBJ or STL file first (or drop one on the view)");
    object = { mesh: meshId };
  } else {
    object = { shape: choice.split("-")[0] };
    if (form.includes("size")) object.size = ["x", "y", "z"].map((a) => Number($(`size-${a}`).value));
    if (form.includes("radius")) object.radius = Number($("radius").value);
    if (form.includes("height")) object.height = Number($("height").value);
  }
  const q = orientation();
  if (q) object.orientation = q;
  return object;
}

function request() {
  return {
    object: objectOf(),
    hand: { finger_scale: parseFingerScale($("finger").value), side: $("side").value },
    skeleton: $("skeleton").value,
    fps: 30,
  };
}

async function failure(res) {
  const problem = await res.json().catch(() => ({ status: res.status, detail: res.statusText }));
  return new Error(`${problem.status}: ${problem.detail}`);
}

async function post(body, accept) {
  const res = await fetch("/grasp", {
    method: "POST",
    headers: { "Content-Type": "application/json", Accept: accept },
    body: JSON.stringify(body),
  });
  if (!res.ok) throw await failure(res);
  return res.blob();
}

// POST /objects with the file itself, then grasp it by the id the server gives.
async function upload(file) {
  const suffix = file.name.split(".").pop().toLowerCase();
  const type = MESH_TYPES[suffix];
  if (!type) throw new Error(`expected a .glb, .obj or .stl file, got '${file.name}'`);
  const query = new URLSearchParams();
  if ($("mesh-size").value) query.set("size", $("mesh-size").value);
  if ($("mesh-up").value) query.set("up", $("mesh-up").value);
  document.body.dataset.loaded = "false";
  status.textContent = `uploading ${file.name}...`;
  const res = await fetch(`/objects?${query}`, { method: "POST", headers: { "Content-Type": type }, body: file });
  if (!res.ok) throw await failure(res);
  const info = await res.json();
  meshId = info.id;
  $("mesh-info").textContent = `${file.name}: id ${info.id}, ${info.extents.map((v) => (100 * v).toFixed(1)).join(" x ")} cm, `
    + `${info.faces} faces, ${info.hulls} hull${info.hulls === 1 ? "" : "s"}`;
  document.body.dataset.meshId = info.id;
  $("shape").value = "mesh";
  showForm();
  return grasp();
}

async function grasp() {
  document.body.dataset.loaded = "false";
  const body = request();
  status.textContent = "simulating...";
  const [glb, jsonBlob] = await Promise.all([
    post(body, "model/gltf-binary"),
    post({ ...body, include_reference: true }, "application/json"),
  ]);
  const gltf = await loader.parseAsync(await glb.arrayBuffer(), "");
  const json = JSON.parse(await jsonBlob.text());
  for (const old of [current, ghost && ghost.root]) if (old) scene.remove(old);
  current = gltf.scene;
  current.traverse((o) => {
    if (o.isMesh) {
      o.castShadow = o.name !== "table";
      o.receiveShadow = true;
    }
  });
  scene.add(current);
  ghost = makeGhost(gltf, json, body.hand.side === "left");
  ghost.root.visible = $("ghost").checked;
  scene.add(ghost.root);
  mixer = new THREE.AnimationMixer(current);
  action = mixer.clipAction(gltf.animations[0]);
  applyLoop();
  action.play();
  mixer.timeScale = ghost.mixer.timeScale = Number($("speed").value);
  // The object is the GLB's own mesh (node "object"): the primitive's or the uploaded mesh,
  // measured as it rests at the clip's start (its pose is in the animation, not the node).
  mixer.update(0);
  const obj = current.getObjectByName("object");
  obj.updateWorldMatrix(true, true);
  const box = new THREE.Box3().setFromObject(obj);
  document.body.dataset.objectExtents = box.getSize(new THREE.Vector3()).toArray().map((v) => v.toFixed(4)).join(" ");
  controls.target.copy(box.getCenter(new THREE.Vector3())).add(new THREE.Vector3(0, 0.03, 0));
  setView(document.body.dataset.view || "thumb");
  offer("glb", glb);
  offer("json", jsonBlob);
  showMetrics(gltf.parser.json.extras.metrics);
  setPaused(false);
  status.textContent = `playing '${gltf.animations[0].name}' (${gltf.animations[0].duration.toFixed(2)} s)`;
  document.body.dataset.loaded = "true";
}

function applyLoop() {
  if (!action) return;
  action.setLoop($("loop").checked ? THREE.LoopRepeat : THREE.LoopOnce, Infinity);
  action.clampWhenFinished = true;
  ghost.action.setLoop(action.loop, Infinity);
  ghost.action.clampWhenFinished = true;
}

function setPaused(paused) {
  if (!action) return;
  action.paused = ghost.action.paused = paused;
  $("play").textContent = paused ? "Play" : "Pause";
  document.body.dataset.paused = String(paused);
}

function seek(t) {
  if (!action) return;
  action.time = ghost.action.time = t;
  action.enabled = ghost.action.enabled = true;
}

const report = (e) => {
  status.textContent = String(e.message || e);
  document.body.dataset.loaded = "failed";
};
$("go").addEventListener("click", () => grasp().catch(report));
$("shape").addEventListener("change", showForm);
$("mesh-file").addEventListener("change", (e) => e.target.files[0] && upload(e.target.files[0]).catch(report));
// Drag and drop a mesh file anywhere on the page.
window.addEventListener("dragover", (e) => {
  e.preventDefault();
  document.body.classList.add("dragging");
});
window.addEventListener("dragleave", () => document.body.classList.remove("dragging"));
window.addEventListener("drop", (e) => {
  e.preventDefault();
  document.body.classList.remove("dragging");
  const file = e.dataTransfer && e.dataTransfer.files[0];
  if (file) upload(file).catch(report);
});
$("play").addEventListener("click", () => {
  if (!action) return;
  const ended = !$("loop").checked && action.time >= action.getClip().duration - 1e-3;
  if (ended) {
    action.reset(); // a clip that ran once to its end starts again
    ghost.action.reset();
  }
  setPaused(ended ? false : !action.paused);
});
$("scrub").addEventListener("input", (e) => {
  if (!action) return;
  setPaused(true);
  seek((Number(e.target.value) / 1000) * action.getClip().duration);
});
$("loop").addEventListener("change", applyLoop);
$("speed").addEventListener("change", (e) => {
  if (mixer) mixer.timeScale = ghost.mixer.timeScale = Number(e.target.value);
});
$("ghost").addEventListener("change", (e) => ghost && (ghost.root.visible = e.target.checked));
for (const name of Object.keys(VIEWS)) $(`view-${name}`).addEventListener("click", () => setView(name));

resize();
renderer.setAnimationLoop(() => {
  const dt = clock.getDelta();
  if (mixer) {
    mixer.update(dt);
    ghost.mixer.update(dt);
    ghost.pose(action.time);
    const duration = action.getClip().duration;
    $("time").textContent = `${action.time.toFixed(2)} / ${duration.toFixed(2)} s`;
    if (!action.paused) $("scrub").value = String(Math.round((1000 * action.time) / duration));
  }
  controls.update();
  renderer.render(scene, camera);
});
// The scene on load: a default grasp, so the page is never empty.
showForm();
grasp().catch(report);
