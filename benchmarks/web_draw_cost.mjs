// What one frame of the Rerun web viewer costs, for several pages side by side in ONE headless Chromium
// session.  Driven by benchmarks/bench_web_view.py --draw-cost; `make test` does not need it.
//
//   node benchmarks/web_draw_cost.mjs --repeats 3 --frames 40 URL_A URL_B ...
//
// For each repeat, for each URL in turn (alternated, so that the machine's load hits all alike): open the
// page, wait until the viewer has drawn it and gone idle (no frame of >= 15 ms for 3 s), then make it draw
// --frames frames: each is asked for by a mouse move over an empty part of the top bar (egui redraws the
// whole window, every view, on any input) and waited for (two animation frames).  Per page it reports the
// median of the frames' wall time (input to the frame after it drawn) and of the viewer's own work per
// frame (the requestAnimationFrame callback, where the WASM viewer lays out and renders), in ms.
// Prints one JSON line: {"pages": {URL: {"wall_ms": [...per repeat], "work_ms": [...]}}, "load": ...}.
import os from "node:os";
import { launch } from "./web_browser.mjs";

const args = process.argv.slice(2);
const opt = { repeats: 3, frames: 40, width: 1600, height: 1000, timeout: 300 };
const urls = [];
for (let i = 0; i < args.length; i++) {
  if (args[i].startsWith("--")) { opt[args[i].slice(2)] = Number(args[i + 1]); i++; } else urls.push(args[i]);
}

const browser = await launch(opt.width, opt.height);
const median = (xs) => { const s = [...xs].sort((a, b) => a - b); const m = s.length >> 1; return s.length % 2 ? s[m] : (s[m - 1] + s[m]) / 2; };
const result = { pages: {}, frames: opt.frames, load_start: os.loadavg()[0] };
try {
  for (const url of urls) result.pages[url] = { wall_ms: [], work_ms: [], drawn_s: [] };
  for (let r = 0; r < opt.repeats; r++) {
    for (const url of urls) {
      const page = await browser.newPage();
      await page.setViewport({ width: opt.width, height: opt.height });
      await page.evaluateOnNewDocument(() => {
        window.__frames = { busy: 0, last: 0, log: [] };
        const raf = window.requestAnimationFrame.bind(window);
        window.requestAnimationFrame = (cb) => raf((t) => {
          const start = performance.now();
          cb(t);
          const end = performance.now();
          window.__frames.log.push(end - start);
          if (window.__frames.log.length > 4000) window.__frames.log.shift();
          if (end - start >= 15) { window.__frames.busy += 1; window.__frames.last = end; }
        });
      });
      const t0 = Date.now();
      await page.goto(url, { waitUntil: "load", timeout: opt.timeout * 1000 });
      const deadline = Date.now() + opt.timeout * 1000;
      while (Date.now() < deadline) {  // drawn and idle: 3 s without a busy frame, after the canvas shows
        await new Promise((res) => setTimeout(res, 500));
        const [visible, idle] = await page.evaluate(() => [
          document.getElementById("the_canvas_id")?.classList.contains("visible"),
          performance.now() - window.__frames.last]);
        if (visible && idle > 3000 && Date.now() - t0 > 8000) break;
      }
      result.pages[url].drawn_s.push((Date.now() - t0) / 1000);
      const x = opt.width - 420, y = 14;  // the empty middle-right of the top bar
      const walls = [], works = [];
      for (let i = 0; i < opt.frames; i++) {
        const before = await page.evaluate(() => window.__frames.log.length);
        const start = Date.now();
        await page.mouse.move(x + (i % 2) * 6, y);
        await page.evaluate(() => new Promise((res) => requestAnimationFrame(() => requestAnimationFrame(res))));
        walls.push(Date.now() - start);
        const done = await page.evaluate((b) => window.__frames.log.slice(b), before);
        if (done.length) works.push(Math.max(...done));
      }
      result.pages[url].wall_ms.push(median(walls.slice(2)));
      result.pages[url].work_ms.push(works.length > 2 ? median(works.slice(2)) : null);
      await page.close();
    }
  }
  result.load_end = os.loadavg()[0];
  console.log(JSON.stringify(result));
} finally {
  await browser.close();
}
