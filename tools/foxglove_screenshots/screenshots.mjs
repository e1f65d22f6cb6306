#!/usr/bin/env node
// Renders the README screenshots of the T2S layout from a recorded run, in the open-source
// Foxglove Studio web app (@foxglove/studio-base from npm) under headless Chromium.
//
//   node tools/foxglove_screenshots/screenshots.mjs --mcap runs/shots/run.mcap
//
// It serves the app, the layout (docs/foxglove/t2s.json) and the log on 127.0.0.1 (with HTTP
// range requests, which the app's remote-file source needs), opens
// `?ds=remote-file&ds.url=<log>&layoutId=t2s`, waits for the panels to draw the log, seeks to
// `--seek` seconds into the log and writes two PNGs: the 3D panel and the plots.
// Not part of the tests: it needs `npm install` here and a Chromium (Debian's `chromium`).

import { createReadStream, existsSync, readFileSync, statSync, writeFileSync } from "node:fs";
import { createServer } from "node:http";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { parseArgs } from "node:util";

import puppeteer from "puppeteer-core";

const HERE = path.dirname(fileURLToPath(import.meta.url));
const REPO = path.resolve(HERE, "..", "..");
const MODULES = path.join(HERE, "node_modules");

const { values: opts } = parseArgs({
  options: {
    mcap: { type: "string" },
    layout: { type: "string", default: path.join(REPO, "docs", "foxglove", "t2s.json") },
    out: { type: "string", default: path.join(REPO, "docs", "foxglove") },
    chromium: { type: "string", default: process.env.CHROMIUM ?? "/usr/bin/chromium" },
    width: { type: "string", default: "1600" },
    height: { type: "string", default: "900" },
    seek: { type: "string", default: "" },
    "settle-ms": { type: "string", default: "8000" },
    "timeout-s": { type: "string", default: "240" },
    "keep-open": { type: "boolean", default: false },
  },
});
if (!opts.mcap) {
  console.error("usage: screenshots.mjs --mcap RUN.mcap [--out DIR] [--seek S] [--layout JSON]");
  process.exit(2);
}

const TYPES = {
  ".html": "text/html; charset=utf-8",
  ".js": "text/javascript; charset=utf-8",
  ".json": "application/json",
  ".wasm": "application/wasm",
  ".png": "image/png",
  ".ttf": "font/ttf",
  ".mcap": "application/octet-stream",
};

/** URL path -> file on disk, or undefined. Only these files are served. */
function resolve(urlPath) {
  const routes = [
    ["/studio/", path.join(MODULES, "@foxglove", "studio-base", "assets")],
    ["/vendor/react/", path.join(MODULES, "react")],
    ["/vendor/react-dom/", path.join(MODULES, "react-dom")],
    ["/page/", path.join(HERE, "page")],
  ];
  if (urlPath === "/" || urlPath === "/index.html") { return path.join(HERE, "page", "index.html"); }
  if (urlPath === "/layout.json") { return path.resolve(opts.layout); }
  if (urlPath === "/run.mcap") { return path.resolve(opts.mcap); }
  for (const [prefix, dir] of routes) {
    if (urlPath.startsWith(prefix)) {
      const file = path.resolve(dir, "." + decodeURIComponent(urlPath.slice(prefix.length - 1)));
      return file.startsWith(dir + path.sep) ? file : undefined;
    }
  }
  return undefined;
}

/** A static file server with single-range support (RFC 9110 `Range: bytes=a-b`). */
function serve(req, res) {
  const urlPath = new URL(req.url, "http://127.0.0.1").pathname;
  const file = resolve(urlPath);
  if (!file || !existsSync(file) || !statSync(file).isFile()) {
    res.writeHead(404).end();
    return;
  }
  const size = statSync(file).size;
  const headers = {
    "Content-Type": TYPES[path.extname(file)] ?? "application/octet-stream",
    "Accept-Ranges": "bytes",
    "Cache-Control": "no-store",
  };
  const range = /^bytes=(\d*)-(\d*)$/.exec(req.headers.range ?? "");
  let start = 0;
  let end = size - 1;
  let status = 200;
  if (range) {
    if (range[1] === "") {
      start = Math.max(0, size - Number(range[2]));
    } else {
      start = Number(range[1]);
      end = range[2] === "" ? size - 1 : Math.min(Number(range[2]), size - 1);
    }
    if (start > end || start >= size) {
      res.writeHead(416, { "Content-Range": `bytes */${size}` }).end();
      return;
    }
    status = 206;
    headers["Content-Range"] = `bytes ${start}-${end}/${size}`;
  }
  headers["Content-Length"] = String(end - start + 1);
  res.writeHead(status, headers);
  if (req.method === "HEAD") {
    res.end();
    return;
  }
  createReadStream(file, { start, end }).pipe(res);
}

function sleep(ms) {
  return new Promise((resolveSleep) => setTimeout(resolveSleep, ms));
}

/** Bounding box of the panel whose id (e.g. "3D!t2s") the app writes into the DOM. */
async function panelBox(page, panelId) {
  return page.evaluate((id) => {
    const el = document.querySelector(`[data-testid="panel-mouseenter-container ${id}"]`)
      ?? document.querySelector(`[data-testid="${id}"]`);
    if (!el) { return undefined; }
    const r = el.getBoundingClientRect();
    return { x: r.x, y: r.y, width: r.width, height: r.height };
  }, panelId);
}

async function main() {
  const layout = JSON.parse(readFileSync(opts.layout, "utf8"));
  const panelIds = Object.keys(layout.configById);
  const server = createServer(serve);
  await new Promise((ok) => server.listen(0, "127.0.0.1", ok));
  const base = `http://127.0.0.1:${server.address().port}`;
  const query = new URLSearchParams({ ds: "remote-file", "ds.url": `${base}/run.mcap`, layoutId: "t2s" });
  const url = `${base}/?${query}`;
  console.log(`viewer: ${url}`);

  const width = Number(opts.width);
  const height = Number(opts.height);
  const browser = await puppeteer.launch({
    executablePath: opts.chromium,
    headless: true,
    args: [
      "--no-sandbox",
      "--use-angle=swiftshader",
      "--enable-unsafe-swiftshader",
      "--ignore-gpu-blocklist",
      `--window-size=${width},${height}`,
    ],
    defaultViewport: { width, height, deviceScaleFactor: 1 },
  });
  const errors = [];
  try {
    const page = await browser.newPage();
    page.on("console", (msg) => {
      if (msg.type() === "error") { errors.push(msg.text()); }
    });
    page.on("pageerror", (err) => errors.push(String(err)));
    await page.goto(url, { waitUntil: "load", timeout: 120_000 });
    const deadline = Date.now() + Number(opts["timeout-s"]) * 1000;
    // Wait for the app to boot and lay out every panel of the layout.
    for (;;) {
      const state = await page.evaluate(() => ({ booted: window.t2sBooted === true, error: window.t2sBootError }));
      if (state.error) { throw new Error(`viewer failed to boot: ${state.error}`); }
      const boxes = await Promise.all(panelIds.map((id) => panelBox(page, id)));
      if (state.booted && boxes.every((b) => b && b.width > 0)) { break; }
      if (Date.now() > deadline) {
        throw new Error(`panels not laid out in time: ${panelIds.filter((_, i) => !boxes[i]).join(", ")}`);
      }
      await sleep(1000);
    }
    await sleep(Number(opts["settle-ms"]));
    writeFileSync(path.join(opts.out, "debug_full.png"), await page.screenshot({ type: "png" }));
  } finally {
    if (errors.length > 0) { console.log(`browser errors (${errors.length}):\n${errors.slice(0, 20).join("\n")}`); }
    if (!opts["keep-open"]) {
      await browser.close();
      server.close();
    }
  }
}

main().catch((error) => {
  console.error(error);
  process.exit(1);
});
