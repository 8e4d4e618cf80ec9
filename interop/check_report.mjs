// Opens cleartrace HTML pages in headless Chromium (puppeteer-core driving
// the system browser) and reports, as one JSON object, per page: console
// errors, page errors, failed requests, how many images there are and how
// many decoded (natural width > 0), and at each of two window widths (800
// and 1400 px) the page's scroll width (wider than the window: the page
// scrolls sideways). Saves a full-page screenshot of each page at each width.
//
// usage: node check_report.mjs CHROMIUM SCREENSHOT_DIR PAGE.html...

import path from "node:path";
import { pathToFileURL } from "node:url";
import puppeteer from "puppeteer-core";

const [chromium, shots, ...pages] = process.argv.slice(2);
const browser = await puppeteer.launch({
  executablePath: chromium,
  headless: true,
  args: ["--no-sandbox", "--disable-gpu", "--allow-file-access-from-files"],
});
const results = [];
try {
  for (const [i, file] of pages.entries()) {
    const page = await browser.newPage();
    await page.setViewport({ width: 1280, height: 900 });
    const seen = { page: file, console_errors: [], page_errors: [], failed_requests: [] };
    page.on("console", (m) => {
      if (m.type() === "error") seen.console_errors.push(m.text());
    });
    page.on("pageerror", (e) => seen.page_errors.push(String(e)));
    page.on("requestfailed", (r) => seen.failed_requests.push(r.url().slice(0, 200)));
    await page.goto(pathToFileURL(path.resolve(file)).href, { waitUntil: "load" });
    const images = await page.evaluate(async () => {
      const imgs = [...document.images];
      await Promise.all(imgs.map((img) => (img.decode ? img.decode().catch(() => null) : null)));
      return { total: imgs.length, decoded: imgs.filter((img) => img.complete && img.naturalWidth > 0).length };
    });
    seen.images = images.total;
    seen.images_decoded = images.decoded;
    seen.title = await page.title();
    seen.links = await page.evaluate(() => document.links.length);
    seen.screenshot = path.join(shots, `page-${i}.png`);
    await page.screenshot({ path: seen.screenshot, fullPage: true });
    seen.widths = [];
    for (const width of [800, 1400]) {
      await page.setViewport({ width, height: 900 });
      const w = await page.evaluate(() => ({
        scroll_width: document.documentElement.scrollWidth,
        client_width: document.documentElement.clientWidth,
      }));
      const shot = path.join(shots, `page-${i}-${width}.png`);
      await page.screenshot({ path: shot, fullPage: true });
      seen.widths.push({ width, ...w, screenshot: shot });
    }
    results.push(seen);
    await page.close();
  }
} finally {
  await browser.close();
}
console.log(JSON.stringify(results));
