// MimicGrasp web viewer: ask the service for a grasp (GLB), play it, show its metrics.
import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

const canvas = document.getElementById("view");
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xf2f2ee);
const camera = new THREE.PerspectiveCamera(40, 1, 0.01, 10);
camera.position.set(0.35, 0.3, -0.35);
const controls = new OrbitControls(camera, canvas);
controls.target.set(0, 0.08, 0);
scene.add(new THREE.HemisphereLight(0xffffff, 0x888877, 2.0));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(0.5, 1, 0.3);
scene.add(sun);

let mixer = null;
let current = null;
const clock = new THREE.Clock();
const loader = new GLTFLoader();
const status = document.getElementById("status");
const metricsBox = document.getElementById("metrics");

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
  const rows = [
    ["Sim (naturalness)", (100 * m.sim).toFixed(1) + " %"],
    ["eta (centroid offset)", (100 * m.eta).toFixed(1) + " %"],
    ["hold success", m.hold_success ? "yes" : "no"],
    ["slip", m.slip_mm.toFixed(1) + " mm"],
    ["max penetration", m.max_penetration_mm.toFixed(1) + " mm"],
    ["all fingertips touch at", m.contact_time === null ? "never" : m.contact_time.toFixed(2) + " s"],
  ];
  metricsBox.innerHTML = rows.map(([k, v]) => `<tr><th>${k}</th><td>${v}</td></tr>`).join("");
}

async function grasp() {
  const body = {
    object: { shape: document.getElementById("shape").value, scale: Number(document.getElementById("scale").value) },
    hand: { finger_scale: parseFingerScale(document.getElementById("finger").value) },
    fps: 30,
  };
  status.textContent = "simulating...";
  const res = await fetch("/grasp", {
    method: "POST",
    headers: { "Content-Type": "application/json", Accept: "model/gltf-binary" },
    body: JSON.stringify(body),
  });
  if (!res.ok) {
    const problem = await res.json();
    status.textContent = `${problem.status}: ${problem.detail}`;
    return;
  }
  const gltf = await loader.parseAsync(await res.arrayBuffer(), "");
  if (current) scene.remove(current);
  current = gltf.scene;
  scene.add(current);
  mixer = new THREE.AnimationMixer(current);
  mixer.clipAction(gltf.animations[0]).play();
  showMetrics(gltf.parser.json.extras.metrics);
  status.textContent = `playing '${gltf.animations[0].name}' (${gltf.animations[0].duration.toFixed(2)} s)`;
  document.body.dataset.loaded = "true";
}

document.getElementById("go").addEventListener("click", () => grasp().catch((e) => (status.textContent = String(e))));
resize();
renderer.setAnimationLoop(() => {
  if (mixer) mixer.update(clock.getDelta());
  controls.update();
  renderer.render(scene, camera);
});
