// Serve docs/ on loopback, open Foxglove Studio (index.html) in headless Chromium connected to a
// Foxglove WebSocket server, wait until it is connected and its panels have filled, save a PNG.
//   node shoot.mjs --ws ws://127.0.0.1:8765 --out ../foxglove-live-view.png [--wait-s 20]
//     [--then "COMMAND"] [--size 1920x1080] [--chromium /usr/bin/chromium]
// --then: a shell command started once Studio is connected (e.g. `amrctl goal X Y`), so that the
// picture is taken while it runs; it is ended after the picture.
import { spawn } from "node:child_process";
import { readFile } from "node:fs/promises";
import http from "node:http";
import path from "node:path";
import { fileURLToPath } from "node:url";

import puppeteer from "puppeteer-core";

const here = path.dirname(fileURLToPath(import.meta.url));
const docs = path.dirname(here);
const alias = await readFile(path.join(here, "subprotocol-alias.js"), "utf8");
const types = { ".html": "text/html", ".js": "text/javascript", ".json": "application/json", ".css": "text/css",
  ".wasm": "application/wasm", ".woff2": "font/woff2", ".png": "image/png", ".svg": "image/svg+xml" };

function option(name, fallback) {
  const i = process.argv.indexOf(`--${name}`);
  if (i >= 0 && i + 1 < process.argv.length) return process.argv[i + 1];
  if (fallback === undefined) throw new Error(`missing --${name}`);
  return fallback;
}

const ws = option("ws");
const out = option("out");
const waitS = Number(option("wait-s", "20"));
const then = option("then", "");
const [width, height] = option("size", "1920x1080").split("x").map(Number);
// docs/ over HTTP; every chunk of Studio's bundle starts with the subprotocol alias, so that it
// also runs in the Web Worker where Studio opens its WebSocket
const server = http.createServer(async (req, res) => {
  const file = path.join(docs, decodeURIComponent(new URL(req.url, "http://x").pathname));
  if (!file.startsWith(docs + path.sep)) return res.writeHead(403).end();
  try {
    let body = await readFile(file);
    if (file.includes(`${path.sep}studio-base${path.sep}assets${path.sep}`) && file.endsWith(".js")) {
      body = Buffer.concat([Buffer.from(alias + "\n"), body]);
    }
    res.writeHead(200, { "content-type": types[path.extname(file)] ?? "application/octet-stream" }).end(body);
  } catch {
    res.writeHead(404).end();
  }
});
await new Promise((r) => server.listen(0, "127.0.0.1", r));
const page = `http://127.0.0.1:${server.address().port}/foxglove-screenshot/index.html`;
const url = `${page}?ds=foxglove-websocket&ds.url=${encodeURIComponent(ws)}&layoutId=amrd`;

const browser = await puppeteer.launch({
  executablePath: option("chromium", "/usr/bin/chromium"),
  headless: true,
  // WebGL (the 3D panel) in software: there is no GPU here
  args: ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
    `--window-size=${width},${height}`],
  defaultViewport: { width, height },
});
try {
  const tab = await browser.newPage();
  const problems = [];
  tab.on("console", async (m) => {
    if (m.type() !== "error" && m.type() !== "warning") return;
    const args = await Promise.all(m.args().map((a) => a.jsonValue().then((v) => JSON.stringify(v)).catch(() => String(a))));
    problems.push(`${m.type()}: ${args.join(" ").slice(0, 400)}`);
  });
  tab.on("pageerror", (e) => problems.push(`page error: ${e.message}`));
  const report = () => {
    if (problems.length) console.log(`the page logged ${problems.length} errors/warnings, the first:\n  ${problems.slice(0, 15).join("\n  ")}`);
  };
  await tab.goto(url, { waitUntil: "load", timeout: 120_000 });
  try {
    // connected: the app bar shows the connection's URL; then let the panels fill
    await tab.waitForFunction((w) => document.body.innerText.includes(w.replace(/^ws:\/\//, "")), { timeout: 120_000 }, ws);
  } catch (e) {
    await tab.screenshot({ path: `${out}.failed.png` });
    console.log(`not connected (${e.message}); the page as it was: ${out}.failed.png; its text:\n${(await tab.evaluate(() => document.body.innerText)).slice(0, 2000)}`);
    report();
    throw e;
  }
  let child;
  if (then) {
    child = spawn(then, { shell: true, stdio: "inherit" });
  }
  await new Promise((r) => setTimeout(r, waitS * 1000));
  // the 3D panel's first-use hint ("Open settings to configure topics and layers") covers its corner
  for (const b of await tab.$$("xpath/.//*[contains(text(), 'Open settings to configure')]/following::button[1]")) {
    await b.click().catch(() => {});
  }
  await new Promise((r) => setTimeout(r, 500));
  await tab.screenshot({ path: out });
  child?.kill();
  console.log(`saved ${out} (${width}x${height}) from ${url}`);
  report();
} finally {
  await browser.close();
  server.close();
}
