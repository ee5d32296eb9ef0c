// Open a Rerun web-viewer page in headless Chromium, wait until the recording has been received
// and the view has stopped changing, and write a screenshot.  Driven by benchmarks/bench_web_view.py
// and tests/test_rerun_web.py (skipped without Chromium); `make test` does not need it.
//
//   node benchmarks/web_screenshot.mjs PAGE_URL OUT.png [--data DATA_URL] [--width 1600] [--height 1000] [--timeout 90]
//                                      [--settle 5] [--time K]   (K: scrub the time cursor to iteration K after drawing)
//                                      [--again S --out2 OUT2.png]  (a second screenshot of the same page S seconds later)
//                                      [--live 1]  (a page that keeps changing: no waiting for it to settle; the
//                                                   screenshot is taken --settle seconds after the canvas shows)
//
// Prints one JSON line, times in seconds since navigation start:
//   load_event_s      the page's load event
//   canvas_s          the viewer's canvas became visible (the WASM viewer is running)
//   data_received_s   the response for DATA_URL (the .rrd) has been received in full
//   drawn_s           the end of the last busy frame (>= 15 ms of work) before 1.5 s without one,
//                     after both of the above
//   frames            busy frames up to then
//   stable_s          after that, the first of two identical screenshots 1 s apart: the picture is final
//   changed_after_stable  whether a screenshot --settle seconds (default 5) later still differs; OUT.png is it
// Chromium: $CHROMIUM or /usr/bin/chromium; puppeteer-core: $PUPPETEER_CORE or .web/node_modules/puppeteer-core
// (`make web-tools` installs both).  Only 127.0.0.1 is reachable from the browser.
import fs from "node:fs";
import { launch } from "./web_browser.mjs";

const [url, out, ...rest] = process.argv.slice(2);
const opt = { width: 1600, height: 1000, timeout: 90, data: null, settle: 5, time: null, again: null, out2: null,
              live: 0 };
for (let i = 0; i < rest.length; i += 2) {
  const key = rest[i].replace(/^--/, "");
  opt[key] = key === "data" || key === "out2" ? rest[i + 1] : Number(rest[i + 1]);
}

const browser = await launch(opt.width, opt.height);
const errors = [];
let t0 = 0, loadEvent = null, dataEnd = opt.data ? null : 0, dataBytes = 0, canvas = null, drawn = null;
const s = (t) => (t === null ? null : Math.round((t - t0)) / 1000);
try {
  const page = await browser.newPage();
  await page.setViewport({ width: opt.width, height: opt.height });
  page.on("console", (m) => { if (m.type() === "error") errors.push(m.text().slice(0, 300)); });
  page.on("load", () => { loadEvent = performance.now(); });
  page.on("requestfinished", async (r) => {
    if (opt.data && r.url() === opt.data) {
      dataEnd = performance.now();
      try { dataBytes = (await r.response()?.buffer())?.length || 0; } catch { /* not buffered */ }
    }
  });
  // Time every animation frame the viewer draws (in page time; converted with the page's clock).
  await page.evaluateOnNewDocument(() => {
    // A frame that takes >= 15 ms did work (ingest, layout, render); egui asks for cheap frames
    // now and then while idle (e.g. to watch the time cursor), which do not count.
    window.__frames = { n: 0, last: 0 };
    const raf = window.requestAnimationFrame.bind(window);
    window.requestAnimationFrame = (cb) => raf((t) => {
      const start = performance.now();
      cb(t);
      const end = performance.now();
      if (end - start >= 15) { window.__frames.n += 1; window.__frames.last = end; }
    });
  });
  t0 = performance.now();
  await page.goto(url, { waitUntil: "load", timeout: opt.timeout * 1000 });
  const deadline = t0 + opt.timeout * 1000;
  let frames = 0;
  while (performance.now() < deadline) {
    await new Promise((r) => setTimeout(r, 250));
    if (canvas === null && await page.evaluate(() => document.getElementById("the_canvas_id")?.classList.contains("visible"))) {
      canvas = performance.now();
    }
    if (canvas !== null && opt.live) break;
    if (canvas === null || dataEnd === null) continue;
    // page clock -> this process's clock: both are monotonic; measure the offset now
    const [pageNow, last, n] = await page.evaluate(() => [performance.now(), window.__frames.last, window.__frames.n]);
    const idle = pageNow - last;
    if (idle >= 1500 && performance.now() - idle > dataEnd) { drawn = performance.now() - idle; frames = n; break; }
  }
  if (opt.time !== null) {
    // Scrub: type the iteration into the time field at the right end of the (collapsed) time panel,
    // then pause with the play/pause button at its left end (the view follows, i.e. plays, the data),
    // and type it again in case the cursor moved in between.
    const setTime = async () => {
      await page.mouse.click(opt.width - 55, opt.height - 15, { clickCount: 3 });
      await page.keyboard.down("Control");
      await page.keyboard.press("KeyA");
      await page.keyboard.up("Control");
      await page.keyboard.type(String(opt.time));
      await page.keyboard.press("Enter");
      await page.keyboard.press("Escape");
      await new Promise((r) => setTimeout(r, 1000));
    };
    await setTime();
    await page.mouse.click(26, opt.height - 14);
    await new Promise((r) => setTimeout(r, 1000));
    await setTime();
    await page.mouse.move(opt.width / 2, opt.height / 2);
  }
  // The picture is final when two screenshots 1 s apart are the same: stable_s is the first of them.
  let stable = null, previous = await page.screenshot({ encoding: "base64" }), previousAt = performance.now();
  while (!opt.live && performance.now() < deadline) {
    await new Promise((r) => setTimeout(r, 1000));
    const shot = await page.screenshot({ encoding: "base64" });
    if (shot === previous) { stable = previousAt; break; }
    previous = shot;
    previousAt = performance.now();
  }
  const first = previous;
  await new Promise((r) => setTimeout(r, opt.settle * 1000));
  const second = await page.screenshot({ encoding: "base64" });
  fs.writeFileSync(out, Buffer.from(second, "base64"));
  let againAt = null;
  if (opt.again !== null && opt.out2) {
    const at = performance.now();
    await new Promise((r) => setTimeout(r, opt.again * 1000));
    fs.writeFileSync(opt.out2, Buffer.from(await page.screenshot({ encoding: "base64" }), "base64"));
    againAt = Math.round(performance.now() - at) / 1000;
  }
  console.log(JSON.stringify({ load_event_s: s(loadEvent), canvas_s: s(canvas), data_received_s: s(dataEnd),
                               data_bytes: dataBytes, drawn_s: s(drawn), frames, stable_s: s(stable),
                               changed_after_stable: first !== second, again_after_s: againAt,
                               console_errors: errors.slice(0, 5) }));
} finally {
  await browser.close();
}
