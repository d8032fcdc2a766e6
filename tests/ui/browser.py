"""Headless Chromium (Debian's /usr/bin/chromium) driven by Playwright, signed in to the operator page.

Also a small command line for the measurement and the README screenshot:

    python -m tests.ui.browser hold --url http://127.0.0.1:P --key K --seconds 150 [--no-raise]
    python -m tests.ui.browser stream --url http://127.0.0.1:P --key K --seconds 150
    python -m tests.ui.browser screenshot --out docs/operator-page.png

`--no-raise` runs Chromium as a desktop user's browser runs: unable to raise its own
threads' priority. As root (this sandbox) Chromium puts its GPU and browser threads at
nice -8, above the control loop; without CAP_SYS_NICE that call fails and they stay at 0.
`stream` is the page's traffic without a browser (one on another machine): it reads the
WebSocket stream, telemetry and frames, and counts them.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from playwright.sync_api import Browser, Page, Playwright, ViewportSize, sync_playwright

CHROMIUM = Path("/usr/bin/chromium")
#: No GPU, no sandbox (root in a container), and nothing that phones home: the machine has no internet.
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
VIEWPORT: ViewportSize = {"width": 1600, "height": 1180}


def launch(pw: Playwright, no_raise: bool = False) -> Browser:
    if not no_raise:
        return pw.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
    wrapper = Path(tempfile.mkdtemp(prefix="apo-chromium-")) / "chromium"
    wrapper.write_text(f'#!/bin/sh\nexec setpriv --bounding-set=-sys_nice {CHROMIUM} "$@"\n')
    wrapper.chmod(0o755)
    return pw.chromium.launch(executable_path=str(wrapper), args=ARGS)


def wait_js(page: Page, expression: str, timeout: float = 10.0) -> None:
    """Poll a JS expression from here: the page's CSP (no eval) rules out Playwright's wait_for_function."""
    deadline = time.monotonic() + timeout
    while not page.evaluate(expression):
        if time.monotonic() > deadline:
            raise TimeoutError(f"{expression!r} still false after {timeout:g} s")
        time.sleep(0.05)


def sign_in(browser: Browser, url: str, key: str) -> Page:
    """A fresh tab (its own session storage) on the page, signed in with `key`, the stream running."""
    page = browser.new_context(viewport=VIEWPORT).new_page()
    page.goto(url + "/")
    page.fill("#api-key", key)
    page.click("#login button[type=submit]")
    page.wait_for_selector("#app:not([hidden])", timeout=10_000)
    wait_js(page, "Number(document.querySelector('#kpis').dataset.updates) > 0")
    return page


def counters(page: Page) -> tuple[int, int]:
    """(stream messages, cell frames) the page has shown so far."""
    updates = page.get_attribute("#kpis", "data-updates") or "0"
    frames = page.get_attribute("#cell", "data-frames") or "0"
    return int(updates), int(frames)


def report(elapsed: float, messages: int, frames: int) -> None:
    rates = f"stream {messages / elapsed:5.1f} msg/s  cell view {frames / elapsed:4.1f} fps"
    print(f"{elapsed:6.0f} s  {rates}", flush=True)


def hold(url: str, key: str, seconds: float, no_raise: bool = False) -> None:
    """Keep the page open (signed in, stream and cell view live) and report the rates it achieved."""
    with sync_playwright() as pw:
        browser = launch(pw, no_raise)
        page = sign_in(browser, url, key)
        wait_js(page, "Number(document.querySelector('#cell').dataset.frames) > 0", 15.0)
        t0, (u0, f0) = time.monotonic(), counters(page)
        end = t0 + seconds
        while time.monotonic() < end:
            time.sleep(min(5.0, max(0.0, end - time.monotonic())))
            u, f = counters(page)
            report(time.monotonic() - t0, u - u0, f - f0)
        browser.close()


def stream(url: str, key: str, seconds: float) -> None:
    """What the page receives, without the page: the WebSocket stream with the cell view on."""
    import asyncio
    import json

    from websockets.asyncio.client import connect

    async def run() -> None:
        async with connect(url.replace("http", "ws", 1) + "/api/v1/stream", max_size=2**22) as ws:
            await ws.send(json.dumps({"key": key, "view": True}))
            loop = asyncio.get_running_loop()
            t0 = last = loop.time()
            messages = frames = 0
            while (now := loop.time()) - t0 < seconds:
                try:
                    msg = await asyncio.wait_for(ws.recv(), 1.0)
                except TimeoutError:
                    continue
                if isinstance(msg, bytes):
                    frames += 1
                else:
                    messages += 1
                if now - last >= 5.0:
                    last = now
                    report(now - t0, messages, frames)

    asyncio.run(run())


def screenshot(out: Path, seconds: float) -> None:
    """The page against a real service: the embedded archive if there is one, else a synthetic one."""
    import httpx

    from service.app import DEFAULT_ARCHIVE
    from tests.service.conftest import make_archive, start_service

    with tempfile.TemporaryDirectory() as tmp:
        archive = DEFAULT_ARCHIVE if (DEFAULT_ARCHIVE / "manifest.json").exists() else None
        if archive is None:
            archive = make_archive(Path(tmp) / "archive", 12)
        svc = start_service(Path(tmp), archive)
        try:
            with sync_playwright() as pw:
                browser = launch(pw)
                page = sign_in(browser, svc.url, svc.key("operator"))
                # A few changes, so the charts show switch events and the audit log has rows.
                with httpx.Client(base_url=svc.url, headers={"Authorization": f"Bearer {svc.key('operator')}"}) as c:
                    for w in ([4, 1, 1, 1, 1, 1], [1, 1, 1, 4, 1, 1], [1, 1, 1, 1, 1, 4]):
                        time.sleep(seconds / 4)
                        c.put("/api/v1/priorities", json={"weights": w}).raise_for_status()
                page.click("#preset-people_present")
                time.sleep(seconds / 4)
                page.screenshot(path=str(out), full_page=True)
                browser.close()
        finally:
            svc.stop()
    print(f"wrote {out} ({'embedded' if archive == DEFAULT_ARCHIVE else 'synthetic'} archive)")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("hold", help="keep the page open against a running service")
    h.add_argument("--url", required=True)
    h.add_argument("--key", default="dev-viewer")
    h.add_argument("--seconds", type=float, default=150.0)
    h.add_argument("--no-raise", action="store_true", help="Chromium may not raise its threads' priority")
    w = sub.add_parser("stream", help="read the page's stream without a browser")
    w.add_argument("--url", required=True)
    w.add_argument("--key", default="dev-viewer")
    w.add_argument("--seconds", type=float, default=150.0)
    s = sub.add_parser("screenshot", help="start a service, open the page, save a screenshot")
    s.add_argument("--out", type=Path, default=Path("docs/operator-page.png"))
    s.add_argument("--seconds", type=float, default=30.0, help="how long the page runs before the picture")
    args = ap.parse_args(argv)
    if args.cmd == "stream":
        stream(args.url.rstrip("/"), args.key, args.seconds)
        return
    if not CHROMIUM.exists():
        sys.exit(f"{CHROMIUM} is missing: apt-get install -y chromium")
    if args.cmd == "hold":
        hold(args.url.rstrip("/"), args.key, args.seconds, args.no_raise)
    else:
        screenshot(args.out, args.seconds)


if __name__ == "__main__":
    main()
