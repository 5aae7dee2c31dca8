"""Open every page of the built book in headless Chromium and fail on what a reader would see broken.

    python tests/render_check.py _build/html _build/screenshots

Serves the book on 127.0.0.1, visits every HTML page, waits for MathJax, and
fails on a missing image, a MathJax error (or TeX left unrendered) or a console
error; saves one full-page screenshot per page.  Needs Debian's ``chromium`` and
``chromium-driver`` and the ``render`` extra (selenium).  Not part of CI.
"""
from __future__ import annotations

import functools
import http.server
import sys
import tempfile
import threading
from pathlib import Path

CHECK_JS = """
const done = arguments[arguments.length - 1];
const finish = () => {
  const imgs = Array.from(document.images);
  done({
    broken_images: imgs.filter(i => !i.complete || i.naturalWidth === 0).map(i => i.getAttribute('src')),
    n_images: imgs.length,
    mathjax_loaded: typeof window.MathJax !== 'undefined' && !!window.MathJax.startup,
    math_sources: document.querySelectorAll('.math').length,
    mjx: document.querySelectorAll('mjx-container').length,
    merror: Array.from(document.querySelectorAll('mjx-merror')).map(e => e.textContent),
    height: Math.max(document.body.scrollHeight, document.documentElement.scrollHeight),
  });
};
if (window.MathJax && MathJax.startup && MathJax.startup.promise) {
  MathJax.startup.promise.then(finish, finish);
} else { finish(); }
"""


def serve(root: Path):
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    handler = functools.partial(Quiet, directory=str(root))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd


def driver(profile: str):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--window-size=1280,900"):
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)


def main(html_dir: str = "_build/html", shots: str = "_build/screenshots") -> int:
    root, out = Path(html_dir), Path(shots)
    if not (root / "index.html").exists():
        print(f"{root / 'index.html'} not found: run `make book` first", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    pages = sorted(p.relative_to(root).as_posix() for p in root.rglob("*.html") if "_static" not in p.parts)
    httpd = serve(root)
    base = f"http://127.0.0.1:{httpd.server_address[1]}/"
    failures = []
    with tempfile.TemporaryDirectory() as profile:
        drv = driver(profile)
        drv.set_script_timeout(60)
        try:
            for page in pages:
                drv.get(base + page)
                r = drv.execute_async_script(CHECK_JS)
                logs = [e for e in drv.get_log("browser") if e["level"] == "SEVERE"]
                problems = []
                if r["broken_images"]:
                    problems.append(f"missing images {r['broken_images']}")
                if r["merror"]:
                    problems.append(f"MathJax errors {r['merror']}")
                if r["math_sources"] and (not r["mathjax_loaded"] or r["mjx"] == 0):
                    problems.append(f"{r['math_sources']} math blocks left unrendered (MathJax loaded: {r['mathjax_loaded']})")
                problems += [f"console: {e['message']}" for e in logs]
                drv.set_window_size(1280, min(int(r["height"]) + 50, 16000))
                shot = out / (page.replace("/", "__").removesuffix(".html") + ".png")
                drv.save_screenshot(str(shot))
                drv.set_window_size(1280, 900)
                status = "FAIL" if problems else "ok"
                print(f"{status:4s} {page}: {r['n_images']} images, {r['mjx']} formulas -> {shot}")
                for p in problems:
                    print(f"     {p}")
                if problems:
                    failures.append(page)
        finally:
            drv.quit()
            httpd.shutdown()
    print(f"{len(pages) - len(failures)} passed, {len(failures)} failed")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main(*sys.argv[1:]))
