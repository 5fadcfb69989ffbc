// Headless Chromium (Debian's, driven by playwright-core) against a running server:
// load the viewer, ask for a grasp, let it play, take a screenshot. Prints one JSON line.
import { chromium } from "playwright-core";

const [url, shot] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--use-gl=swiftshader",
         "--enable-unsafe-swiftshader", "--no-first-run", "--disable-component-update", "--disable-sync"],
});
const page = await browser.newPage({ viewport: { width: 1000, height: 640 } });
const errors = [];
page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });
page.on("pageerror", (e) => errors.push(String(e)));
await page.goto(url, { waitUntil: "load" });
await page.selectOption("#shape", "cylinder");
await page.fill("#scale", "0.8");
await page.click("#go");
await page.waitForSelector("body[data-loaded=true]", { timeout: 60000 });
await page.waitForTimeout(1500);
await page.screenshot({ path: shot });
const stats = await page.evaluate(() => {
  const c = document.getElementById("view");
  const tmp = document.createElement("canvas");
  tmp.width = 200; tmp.height = 120;
  const ctx = tmp.getContext("2d");
  ctx.drawImage(c, 0, 0, tmp.width, tmp.height);
  const px = ctx.getImageData(0, 0, tmp.width, tmp.height).data;
  const colours = new Set();
  for (let i = 0; i < px.length; i += 4) colours.add((px[i] >> 3) << 10 | (px[i + 1] >> 3) << 5 | (px[i + 2] >> 3));
  return { colours: colours.size, status: document.getElementById("status").textContent,
           metrics: document.getElementById("metrics").rows.length };
});
console.log(JSON.stringify({ errors, ...stats }));
await browser.close();
