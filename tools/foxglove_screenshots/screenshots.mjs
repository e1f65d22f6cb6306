#!/usr/bin/env node
// Renders the README screenshots of the T2S layout from a recorded run, in the open-source
// Foxglove Studio web app (@foxglove/studio-base from npm) under headless Chromium.
//
//   node tools/foxglove_screenshots/screenshots.mjs --mcap runs/shots/run.mcap
//   node tools/foxglove_screenshots/screenshots.mjs --ws ws://127.0.0.1:8765 --out /tmp
//
// It serves the app, the layout (docs/foxglove/t2s.json) and the log on 127.0.0.1 (with HTTP
// range requests, which the app's remote-file source needs) and opens
// `?ds=remote-file&ds.url=<log>&layoutId=t2s&time=<t>`; once every panel draws the log it crops
// two PNGs from the page: the 3D panel at --at-3d and the plots at --at-plots (fractions of the
// log). With --ws it joins a live bridge instead and writes the whole layout (t2s_live.png).
// --full also writes the whole page of each picture; a timeout writes failure.png.
// Not part of the tests: it needs `npm ci` here and a Chromium (Debian's `chromium`).

import { readFileSync, statSync, writeFileSync } from "node:fs";
import { open } from "node:fs/promises";
import { createServer } from "node:http";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { parseArgs } from "node:util";

import { McapIndexedReader } from "@mcap/core";
import { PNG } from "pngjs";
import puppeteer from "puppeteer-core";
import send from "send";

const HERE = path.dirname(fileURLToPath(import.meta.url));
const REPO = path.resolve(HERE, "..", "..");
const MODULES = path.join(HERE, "node_modules");

const { values: opts } = parseArgs({
  options: {
    mcap: { type: "string" },
    ws: { type: "string" },
    layout: { type: "string", default: path.join(REPO, "docs", "foxglove", "t2s.json") },
    out: { type: "string", default: path.join(REPO, "docs", "foxglove") },
    chromium: { type: "string", default: process.env.CHROMIUM ?? "/usr/bin/chromium" },
    width: { type: "string", default: "1800" },
    height: { type: "string", default: "1000" },
    "at-3d": { type: "string", default: "0.015" },
    "at-plots": { type: "string", default: "1.0" },
    full: { type: "boolean", default: false },
    "settle-ms": { type: "string", default: "2000" },
    "min-pixels": { type: "string", default: "1000" },
    "timeout-s": { type: "string", default: "240" },
  },
});
if (!opts.mcap === !opts.ws) {
  console.error("usage: screenshots.mjs (--mcap RUN.mcap | --ws ws://127.0.0.1:PORT) [--out DIR]"
    + " [--at-3d F] [--at-plots F] [--layout JSON]");
  process.exit(2);
}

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
  if (urlPath === "/run.mcap" && opts.mcap) { return path.resolve(opts.mcap); }
  for (const [prefix, dir] of routes) {
    if (urlPath.startsWith(prefix)) {
      const file = path.resolve(dir, "." + decodeURIComponent(urlPath.slice(prefix.length - 1)));
      return file.startsWith(dir + path.sep) ? file : undefined;
    }
  }
  return undefined;
}

/** The static files of `resolve`, with range requests (`send` answers them). */
function serve(req, res) {
  const urlPath = new URL(req.url, "http://127.0.0.1").pathname;
  if (urlPath === "/favicon.ico") {
    res.writeHead(204).end();
    return;
  }
  const file = resolve(urlPath);
  if (!file) {
    res.writeHead(404).end();
    return;
  }
  send(req, file, { cacheControl: false, etag: false }).pipe(res);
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

/** First and last log time (ns) of an indexed MCAP file, from its statistics record. */
async function logTimeRange(file) {
  const handle = await open(file, "r");
  try {
    const readable = {
      size: async () => BigInt((await handle.stat()).size),
      read: async (offset, size) => {
        const buffer = new Uint8Array(Number(size));
        await handle.read(buffer, 0, buffer.length, Number(offset));
        return buffer;
      },
    };
    const reader = await McapIndexedReader.Initialize({ readable });
    if (!reader.statistics) { throw new Error(`${file}: no statistics record`); }
    return [reader.statistics.messageStartTime, reader.statistics.messageEndTime];
  } finally {
    await handle.close();
  }
}

/** RFC 3339 text of a time in ns since the epoch, as the viewer's `time` URL parameter takes it. */
function rfc3339(ns) {
  const seconds = ns / 1_000_000_000n;
  const nanos = ns % 1_000_000_000n;
  const date = new Date(Number(seconds) * 1000).toISOString().slice(0, 19);
  return `${date}.${String(nanos).padStart(9, "0")}Z`;
}

/** The whole page as a decoded PNG. */
async function grab(page) {
  return PNG.sync.read(Buffer.from(await page.screenshot({ type: "png" })));
}

/** The region `box` (CSS px, device scale 1) of a decoded page image. */
function crop(png, box) {
  const x = Math.max(0, Math.round(box.x));
  const y = Math.max(0, Math.round(box.y));
  const width = Math.min(png.width - x, Math.round(box.width));
  const height = Math.min(png.height - y, Math.round(box.height));
  const out = new PNG({ width, height });
  PNG.bitblt(png, out, x, y, width, height, 0, 0);
  return out;
}

/** Pixels of an image drawn in a saturated colour: the data of a panel, not its chrome. */
function colourfulPixels(png) {
  let count = 0;
  for (let i = 0; i < png.data.length; i += 4) {
    const r = png.data[i];
    const g = png.data[i + 1];
    const b = png.data[i + 2];
    if (Math.max(r, g, b) - Math.min(r, g, b) > 80) { count += 1; }
  }
  return count;
}

/** Smallest box holding all the given boxes. */
function union(boxes) {
  const x = Math.min(...boxes.map((b) => b.x));
  const y = Math.min(...boxes.map((b) => b.y));
  const right = Math.max(...boxes.map((b) => b.x + b.width));
  const bottom = Math.max(...boxes.map((b) => b.y + b.height));
  return { x, y, width: right - x, height: bottom - y };
}

/**
 * Opens the viewer at `url`, waits until every panel of the layout draws data (and, from a log,
 * stops changing) and returns the page image it judged and the panels' boxes (id -> box).
 */
async function openViewer(page, url, panelIds, height, live) {
  await page.goto(url, { waitUntil: "load", timeout: 120_000 });
  const deadline = Date.now() + Number(opts["timeout-s"]) * 1000;
  // The app boots and lays out every panel of the layout.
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
  // A first-run hint of the 3D panel and the data source sidebar cover the panels: close both.
  for (const button of await page.$$('button[aria-label="Dismiss"]')) { await button.click(); }
  const sidebarOpen = await page.evaluate(() => document.body.innerText.includes("CURRENT SOURCE"));
  if (sidebarOpen) { await page.click('[data-sidebar-key="connection"]'); }
  await page.mouse.move(0, height - 1);
  // Every panel draws data and keeps drawing the same: the log is loaded. A plot must hold at
  // least --min-pixels coloured pixels (its lines), the 3D panel a fifth of that.
  const boxes = Object.fromEntries(
    await Promise.all(panelIds.map(async (id) => [id, await panelBox(page, id)])),
  );
  let previous = {};
  for (;;) {
    await sleep(Number(opts["settle-ms"]));
    const image = await grab(page);
    const counts = {};
    for (const id of panelIds) { counts[id] = colourfulPixels(crop(image, boxes[id])); }
    const minimum = (id) => Number(opts["min-pixels"]) / (id.startsWith("3D!") ? 5 : 1);
    const drawn = panelIds.every((id) => counts[id] >= minimum(id));
    const steady = live || panelIds.every((id) => Math.abs(counts[id] - (previous[id] ?? -1e9)) <= 0.01 * counts[id]);
    if (drawn && steady) {
      console.log(`panels drawn (coloured pixels): ${JSON.stringify(counts)}`);
      return { image, boxes };
    }
    if (Date.now() > deadline) {
      const file = path.join(opts.out, "failure.png");
      writeFileSync(file, PNG.sync.write(image));
      throw new Error(`panels without data in time (coloured pixels): ${JSON.stringify(counts)}; see ${file}`);
    }
    previous = counts;
  }
}

async function main() {
  const layout = JSON.parse(readFileSync(opts.layout, "utf8"));
  const panelIds = Object.keys(layout.configById);
  const server = createServer(serve);
  await new Promise((ok) => server.listen(0, "127.0.0.1", ok));
  const base = `http://127.0.0.1:${server.address().port}`;
  let viewerUrl;
  let shots;
  if (opts.ws) {
    // Live: the bridge of a running stack; one picture of the whole layout.
    const query = new URLSearchParams({ ds: "foxglove-websocket", "ds.url": opts.ws, layoutId: "t2s" });
    viewerUrl = () => `${base}/?${query}`;
    shots = [{ name: "t2s_live.png", at: 0, panels: panelIds }];
  } else {
    const [start, end] = await logTimeRange(opts.mcap);
    /** The viewer's URL, the playback position at `fraction` of the log. */
    viewerUrl = (fraction) => {
      const at = start + BigInt(Math.round(Number(end - start) * fraction));
      const query = new URLSearchParams({
        ds: "remote-file",
        "ds.url": `${base}/run.mcap`,
        layoutId: "t2s",
        time: rfc3339(at),
      });
      return `${base}/?${query}`;
    };
    // Each picture: file name, playback position (fraction of the log), panels it shows.
    shots = [
      { name: "t2s_3d.png", at: Number(opts["at-3d"]), panels: panelIds.filter((id) => id.startsWith("3D!")) },
      { name: "t2s_plots.png", at: Number(opts["at-plots"]), panels: panelIds.filter((id) => id.startsWith("Plot!")) },
    ];
  }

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
      if (msg.type() === "error") { errors.push(`${msg.text()} ${msg.location()?.url ?? ""}`); }
    });
    page.on("pageerror", (err) => errors.push(String(err)));
    for (const shot of shots) {
      const url = viewerUrl(shot.at);
      console.log(`viewer: ${url}`);
      const { image, boxes } = await openViewer(page, url, panelIds, height, Boolean(opts.ws));
      if (opts.full) {
        writeFileSync(path.join(opts.out, shot.name.replace(".png", "_full.png")), PNG.sync.write(image));
      }
      const clip = union(shot.panels.map((id) => boxes[id]));
      const file = path.join(opts.out, shot.name);
      writeFileSync(file, PNG.sync.write(crop(image, clip)));
      console.log(`wrote ${file} (${Math.round(clip.width)}x${Math.round(clip.height)}, ${statSync(file).size} bytes)`);
    }
  } finally {
    if (errors.length > 0) { console.log(`browser errors (${errors.length}):\n${errors.slice(0, 20).join("\n")}`); }
    await browser.close();
    server.close();
  }
}

main().catch((error) => {
  console.error(error);
  process.exit(1);
});
