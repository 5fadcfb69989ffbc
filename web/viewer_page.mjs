// The viewer as a product page, driven in headless Chromium over the DevTools protocol
// (playwright-core): the scene on load, playback, camera presets, ghost, side and skeleton,
// downloads, a sized object in an orientation. Prints one JSON line of what it saw;
// screenshots go to the folder given. With a mesh file as a third argument it only loads the
// page and drops that file on the view (the upload, then the grasp by its id).
import { readFileSync } from "node:fs";
import { basename } from "node:path";
import { chromium } from "playwright-core";

const [url, folder, meshPath, meshSize, meshUp] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--use-gl=swiftshader",
         "--enable-unsafe-swiftshader", "--no-first-run", "--disable-component-update", "--disable-sync"],
});
const page = await browser.newPage({ viewport: { width: 900, height: 600 } });
const errors = [];
let expected = null; // a status the next step provokes on purpose: its "Failed to load resource" is no error
page.on("console", (m) => {
  if (m.type() === "error" && !(expected && m.text().includes(`status of ${expected}`))) errors.push(m.text());
});
page.on("pageerror", (e) => errors.push(String(e)));
const out = { errors };
const time = async () => Number((await page.textContent("#time")).split("/")[0]);
// Clip seconds per wall second over at least 1.5 s, measured inside the page at animation
// frames (the viewer writes #time once a frame, and a loaded software renderer may draw only
// a frame or two a second): each frame's advance is taken modulo the clip's duration (the
// clip loops) and summed, so the figure does not depend on the frame rate.
const rate = () => page.evaluate(() => new Promise((resolve) => {
  const read = () => document.getElementById("time").textContent.split("/").map((v) => Number(v.replace("s", "")));
  let start = null, last = null, advanced = 0;
  const tick = () => {
    const [t, duration] = read(); const now = performance.now();
    if (start === null) start = now;
    else advanced += (t - last + duration) % duration;
    last = t;
    if (now - start >= 1500) return resolve(advanced / ((now - start) / 1000));
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
}));
const colours = () => page.evaluate(() => {
  const c = document.getElementById("view");
  const tmp = document.createElement("canvas");
  tmp.width = 200; tmp.height = 120;
  const ctx = tmp.getContext("2d");
  ctx.drawImage(c, 0, 0, tmp.width, tmp.height);
  const px = ctx.getImageData(0, 0, tmp.width, tmp.height).data;
  const set = new Set();
  for (let i = 0; i < px.length; i += 4) set.add((px[i] >> 3) << 10 | (px[i + 1] >> 3) << 5 | (px[i + 2] >> 3));
  return set.size;
});
const shot = async (name) => {
  await page.waitForTimeout(400);
  const buf = await page.locator("#view").screenshot({ path: `${folder}/${name}.png` });
  return buf.toString("base64");
};
const scrub = (v) => page.$eval("#scrub", (el, value) => {
  el.value = String(value);
  el.dispatchEvent(new Event("input", { bubbles: true }));
}, v);

const lastJson = () => page.evaluate(async () => (await (await fetch(document.getElementById("dl-json").href)).json()));

await page.goto(url, { waitUntil: "load" });
await page.waitForSelector("body[data-loaded=true]", { timeout: 90000 }); // no click: the scene on load
if (meshPath) {
  // Drop the file on the view, as a user drags it from their desktop.
  await page.selectOption("#shape", "mesh"); await page.fill("#mesh-size", meshSize);
  if (meshUp) await page.selectOption("#mesh-up", meshUp);
  const bytes = readFileSync(meshPath).toString("base64");
  const drop = await page.evaluateHandle(([name, b64]) => {
    const data = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
    const transfer = new DataTransfer();
    transfer.items.add(new File([data], name));
    return transfer;
  }, [basename(meshPath), bytes]);
  await page.dispatchEvent("#view", "dragover", { dataTransfer: drop });
  const dragging = await page.evaluate(() => document.body.classList.contains("dragging"));
  await page.dispatchEvent("#view", "drop", { dataTransfer: drop });
  await page.waitForSelector("body[data-loaded=true]", { timeout: 90000 });
  await scrub(650);
  await shot("dropped-mesh");
  const json = await lastJson();
  out.drop = { dragging, meshId: await page.getAttribute("body", "data-mesh-id"), info: await page.textContent("#mesh-info"),
    extents: (await page.getAttribute("body", "data-object-extents")).split(" ").map(Number),
    requested: json.request.object, status: await page.textContent("#status"), colours: await colours() };
  console.log(JSON.stringify(out));
  await browser.close();
  process.exit(0);
}
out.onLoad = { status: await page.textContent("#status"), colours: await colours(),
  metrics: await page.$$eval("#metrics tr", (rows) => rows.map((r) => [r.querySelector("th small").textContent, r.querySelector("td").textContent])) };
out.downloads = await page.evaluate(async () => {
  const glb = new Uint8Array(await (await fetch(document.getElementById("dl-glb").href)).arrayBuffer());
  const json = await (await fetch(document.getElementById("dl-json").href)).json();
  return { glb: String.fromCharCode(...glb.slice(0, 4)), glbName: document.getElementById("dl-glb").download,
    jsonFrames: json.frames.time.length, reference: json.reference.dof.length };
});
await page.click("#play"); // pause
out.pause = { paused: await page.getAttribute("body", "data-paused"), rate: await rate() };
await scrub(500); await page.waitForTimeout(600);
out.scrub = { half: await time(), duration: Number((await page.textContent("#time")).split("/")[1].replace("s", "")) };
out.speed = {};
for (const speed of ["2", "0.25"]) {
  await page.selectOption("#speed", speed); await scrub(0); await page.click("#play");
  out.speed[speed] = await rate();
  await page.click("#play");
}
await page.selectOption("#speed", "1");
await page.uncheck("#loop"); await scrub(970); await page.waitForTimeout(200);
await page.click("#play"); await page.waitForTimeout(1500);
out.noLoop = await time();
await page.click("#play"); // paused at the end: scrub to the grasp and look
await scrub(650);
const views = {};
for (const name of ["front", "thumb", "top"]) {
  await page.click(`#view-${name}`);
  views[name] = await shot(`view-${name}`);
}
out.views = { distinct: new Set(Object.values(views)).size, view: await page.getAttribute("body", "data-view") };
await page.click("#view-thumb");
const withGhost = await shot("ghost-on");
await page.uncheck("#ghost");
const without = await shot("ghost-off");
out.ghostChanges = withGhost !== without;
await page.check("#ghost");
await page.selectOption("#side", "left"); await page.selectOption("#skeleton", "webxr");
await page.selectOption("#shape", "cube"); await page.fill("#scale", "0.9");
await page.click("#go");
await page.waitForSelector("body[data-loaded=true]", { timeout: 90000 });
await scrub(650);
out.left = await page.evaluate(async () => {
  const glb = new Uint8Array(await (await fetch(document.getElementById("dl-glb").href)).arrayBuffer());
  const len = new DataView(glb.buffer).getUint32(12, true);
  const doc = JSON.parse(new TextDecoder().decode(glb.slice(20, 20 + len)));
  return { side: doc.extras.side, wrist: doc.nodes.some((n) => n.name === "index-finger-phalanx-proximal") };
});
await shot("left-cube");
out.left.colours = await colours();
out.left.status = await page.textContent("#status");
// A sized form in an orientation: a 5 x 5 x 12 cm box turned 90 degrees about x (lying).
await page.selectOption("#side", "right"); await page.selectOption("#shape", "box");
out.sized = { scaleHidden: await page.isHidden("#scale"), radiusHidden: await page.isHidden("#radius") };
await page.fill("#size-x", "0.05"); await page.fill("#size-y", "0.05"); await page.fill("#size-z", "0.12");
await page.selectOption("#orient-axis", "x"); await page.fill("#orient-angle", "90");
await page.click("#go");
await page.waitForSelector("body[data-loaded=true]", { timeout: 90000 });
await scrub(650);
await shot("lying-box");
out.sized.extents = (await page.getAttribute("body", "data-object-extents")).split(" ").map(Number);
out.sized.requested = (await lastJson()).request.object;
out.sized.firstZ = (await lastJson()).frames.object_pos[0][2];
// A capsule, standing; then an extent out of range: the server's problem, shown as it is.
await page.selectOption("#shape", "capsule"); await page.fill("#orient-angle", "0");
out.sized.heightShown = !(await page.isHidden("#height"));
await page.fill("#radius", "0.02"); await page.fill("#height", "0.11");
await page.click("#go");
await page.waitForSelector("body[data-loaded=true]", { timeout: 90000 });
out.sized.capsule = (await page.getAttribute("body", "data-object-extents")).split(" ").map(Number);
await page.fill("#height", "0.5");
expected = 422;
await page.click("#go");
await page.waitForSelector("body[data-loaded=failed]", { timeout: 30000 });
out.sized.error = await page.textContent("#status");
await page.waitForTimeout(300);
expected = null;
console.log(JSON.stringify(out));
await browser.close();
