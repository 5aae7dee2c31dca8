"""Open every page of the built book in headless Chromium and fail on what a reader would see broken.

    python tests/render_check.py _build/html _build/screenshots

Serves the book on 127.0.0.1, visits every HTML page, waits for MathJax, and
fails on a missing image, a MathJax error (or TeX left unrendered) or a console
error; saves one full-page screenshot per page.  Before any browser starts, every page's HTML is
read for what a failed execution leaves behind (an error output, a traceback, a stderr output, a
cross-reference left unresolved; a missing glue key leaves no trace in the HTML, and
tests/test_repo.py checks those): ``--static`` runs only that part, without Chromium.  Needs Debian's
``chromium`` and ``chromium-driver`` and the ``render`` extra (selenium).  Not part of CI.
"""
from __future__ import annotations

import functools
import html
import http.server
import re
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


# what myst-nb and Sphinx leave in a page when a cell failed or a reference did not resolve
_STATIC_MARKS = (
    (re.compile(r'class="[^"]*\boutput traceback\b'), "an error output (a cell raised)"),
    (re.compile(r"Traceback \(most recent call last\)"), "a Python traceback"),
    (re.compile(r'class="[^"]*\boutput stderr\b'), "a stderr output"),
    # a resolved reference is a link (<a ...><span class="std std-numref">); an unresolved one stays "xref"
    (re.compile(r'<(?:span|code) class="xref std std-(?:numref|ref|doc)\b'), "an unresolved reference"),
    (re.compile(r'class="[^"]*\bsystem-message\b'), "a docutils system message"),
)


# what a reader should not see: a table left as pipes (outside code), an assert in a visible cell input
_RAW_TABLE = re.compile(r"\|\s*:?(?:-{3,}|[\u2013\u2014][-\u2013\u2014]*):?\s*\|")   # smart quotes turn --- into a dash
_ASSERT_KEYWORD = re.compile(r'<span class="k">assert</span>')


def _without(page_html: str, tag: str) -> str:
    return re.sub(rf"<{tag}\b.*?</{tag}>", " ", page_html, flags=re.S)


def reader_problems(page_html: str) -> list[str]:
    """A pipe table that did not render (its delimiter row in the page's text, code blocks aside),
    and an ``assert`` statement in a cell input a reader sees (collapsed inputs and removed ones aside)."""
    out = []
    text = html.unescape(re.sub(r"<[^>]+>", " ", _without(_without(page_html, "pre"), "script")))
    for m in _RAW_TABLE.finditer(text):
        out.append(f"a table left as text: {' '.join(text[max(0, m.start() - 60): m.end() + 60].split())!r}")
    shown = _without(page_html, "details")
    n = len(_ASSERT_KEYWORD.findall(shown))
    if n:
        out.append(f"{n} assert statement(s) in visible cell inputs")
    return out


def static_problems(page_html: str) -> list[str]:
    """What in a built page shows that its build went wrong, each with the text it was found in,
    and what a reader should not see (:func:`reader_problems`)."""
    out = reader_problems(page_html)
    for pattern, what in _STATIC_MARKS:
        for m in pattern.finditer(page_html):
            near = html.unescape(re.sub(r"<[^>]+>", " ", page_html[m.start(): m.end() + 160]))
            out.append(f"{what}: {' '.join(near.split())[:120]!r}")
    return out


def static_check(root: Path, pages: list[str]) -> list[str]:
    failures = []
    for page in pages:
        problems = static_problems((root / page).read_text(encoding="utf-8", errors="replace"))
        if problems:
            failures.append(page)
            print(f"FAIL {page}:")
            for p in problems[:10]:
                print(f"     {p}")
    print(f"static check: {len(pages) - len(failures)} pages clean, {len(failures)} with a failed build's traces")
    return failures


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


def visit(drv, url: str):
    """The page's check result, loading it once more if the script times out (a redirect page can
    navigate away under it); None if it times out again."""
    from selenium.common.exceptions import TimeoutException
    for _ in range(2):
        drv.get(url)
        try:
            return drv.execute_async_script(CHECK_JS)
        except TimeoutException:
            pass
    return None


def main(*argv: str) -> int:
    static_only = "--static" in argv
    args = [a for a in argv if a != "--static"]
    root, out = Path(args[0] if args else "_build/html"), Path(args[1] if len(args) > 1 else "_build/screenshots")
    if not (root / "index.html").exists():
        print(f"{root / 'index.html'} not found: run `make book` first", file=sys.stderr)
        return 2
    pages = sorted(p.relative_to(root).as_posix() for p in root.rglob("*.html")
                   if "_static" not in p.parts and "_sources" not in p.parts)
    static_failures = static_check(root, pages)
    if static_only:
        return 1 if static_failures else 0
    out.mkdir(parents=True, exist_ok=True)
    httpd = serve(root)
    base = f"http://127.0.0.1:{httpd.server_address[1]}/"
    failures = []
    with tempfile.TemporaryDirectory() as profile:
        drv = driver(profile)
        drv.set_script_timeout(60)
        try:
            for page in pages:
                r = visit(drv, base + page)
                if r is None:
                    print(f"FAIL {page}: the page's check script timed out twice (60 s each)")
                    failures.append(page)
                    continue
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
    failures = sorted(set(failures) | set(static_failures))
    print(f"{len(pages) - len(failures)} passed, {len(failures)} failed")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main(*sys.argv[1:]))
