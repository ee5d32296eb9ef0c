// Headless Chromium as the benchmarks and tests use it (benchmarks/web_screenshot.mjs, web_draw_cost.mjs):
// software rendering (SwiftShader; without --enable-unsafe-swiftshader WebGL2 is refused and the viewer
// shows "failed to create wgpu surface"), only 127.0.0.1 reachable, no crash reporter. Chromium runs in
// its own process group (puppeteer starts it detached): on SIGINT, SIGTERM or SIGHUP all of it is ended,
// so a browser never outlives the script that started it.
// Chromium: $CHROMIUM or /usr/bin/chromium; puppeteer-core: $PUPPETEER_CORE or .web/node_modules/puppeteer-core
// (`make web-tools` installs both).
import { createRequire } from "node:module";
import path from "node:path";
import fs from "node:fs";
import { fileURLToPath } from "node:url";

const here = path.dirname(fileURLToPath(import.meta.url));
const candidates = [process.env.PUPPETEER_CORE, path.join(here, "..", ".web", "node_modules", "puppeteer-core")].filter(Boolean);
const found = candidates.find((p) => fs.existsSync(p));
if (!found) { console.error("puppeteer-core not found: set PUPPETEER_CORE or run `make web-tools`"); process.exit(3); }
const puppeteer = createRequire(import.meta.url)(found);

export async function launch(width, height) {
  const browser = await puppeteer.launch({
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    headless: true,
    handleSIGINT: false, handleSIGTERM: false, handleSIGHUP: false,  // handled below
    args: ["--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
           "--disable-crash-reporter", "--disable-breakpad",
           "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1", `--window-size=${width},${height}`],
  });
  for (const sig of ["SIGINT", "SIGTERM", "SIGHUP"]) {
    process.on(sig, () => {
      try { process.kill(-browser.process().pid, "SIGKILL"); } catch { /* gone already */ }
      process.exit(128 + { SIGINT: 2, SIGTERM: 15, SIGHUP: 1 }[sig]);
    });
  }
  return browser;
}
