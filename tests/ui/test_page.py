"""The operator page in real headless Chromium against a real `apo-morl serve` process (secured keys)."""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import httpx
import pytest
from playwright.sync_api import Browser, Page, sync_playwright

from tests.service.conftest import Service, make_archive, start_service
from tests.ui.browser import CHROMIUM, counters, launch, sign_in, wait_js

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} is missing (apt-get install -y chromium)"),
]

T = TypeVar("T")
OBJ = ("throughput", "cycle_time", "energy", "precision", "wear", "safety")


@pytest.fixture(scope="module")
def svc(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    tmp = tmp_path_factory.mktemp("ui")
    service = start_service(tmp, make_archive(tmp / "archive", 12))
    yield service
    assert service.stop() == 0  # an open page must not hold up SIGTERM
    assert "service stopped cleanly" in service.log()


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with sync_playwright() as pw:
        b = launch(pw)
        yield b
        b.close()


@pytest.fixture
def admin(svc: Service) -> Iterator[httpx.Client]:
    """REST as admin; afterwards the cell is back to no pin, neutral context, equal priorities."""
    with svc.client("admin") as c:
        yield c
        c.delete("/api/v1/policies/pin").raise_for_status()
        c.post("/api/v1/context", json={}).raise_for_status()
        c.put("/api/v1/priorities", json={"weights": [1] * 6}).raise_for_status()


def open_page(browser: Browser, svc: Service, role: str) -> tuple[Page, list[str]]:
    """A signed-in tab and the console errors it logs from then on."""
    page = sign_in(browser, svc.url, svc.key(role))
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    return page, errors


def toast(page: Page) -> str:
    page.wait_for_selector("#errors .toast", timeout=5_000)
    return page.inner_text("#errors")


def wait_for(predicate: Callable[[], T], timeout: float = 5.0, what: str = "condition") -> T:
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_page_loads_refuses_a_bad_key_and_signs_in(browser: Browser, svc: Service) -> None:
    page = browser.new_page()
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    response = page.goto(svc.url + "/")
    assert response is not None and response.status == 200
    assert "default-src 'none'" in response.headers["content-security-policy"]
    assert page.title().startswith("APO-MORL")
    assert page.is_visible("#login") and not page.is_visible("#app")
    page.fill("#api-key", "not-a-key")
    page.click("#login button[type=submit]")
    wait_js(page, "document.querySelector('#login-error').textContent.length > 0")
    assert "Refused (401): unknown API key" in page.inner_text("#login-error")
    page.fill("#api-key", svc.key("viewer"))
    page.click("#login button[type=submit]")
    page.wait_for_selector("#app:not([hidden])")
    assert page.inner_text("#role") == "viewer"
    page.wait_for_selector("#pareto g.entry")
    assert page.locator("#pareto g.entry").count() == 12
    # The key lives in this tab's session storage, never in a URL.
    assert page.evaluate("sessionStorage.getItem('apo-morl.api-key')") == svc.key("viewer")
    assert svc.key("viewer") not in page.url
    page.wait_for_selector("#audit tbody tr")
    # The 401 above is the only console error: no CSP violation, no missing asset, no script error.
    assert [e for e in errors if "401" not in e] == []
    page.context.close()


def test_kpis_and_loop_statistics_update_at_5_hz_or_more(browser: Browser, svc: Service) -> None:
    page, errors = open_page(browser, svc, "operator")
    tick0 = int(page.inner_text("#st-tick"))
    sim0 = page.inner_text("#st-sim_time")
    u0, _ = counters(page)
    time.sleep(2.0)
    u1, _ = counters(page)
    assert u1 - u0 >= 10, f"{u1 - u0} stream messages in 2 s"
    tick1 = int(page.inner_text("#st-tick"))
    assert tick1 >= tick0 + 25  # 20 Hz loop
    assert page.inner_text("#st-sim_time") != sim0
    assert page.inner_text("#kpi-throughput_ppm") != "–"
    assert int(page.inner_text("#loop-ticks")) >= tick1 - 5
    assert page.inner_text("#loop-missed").isdigit()
    # The timing chart has drawn the last ticks.
    drawn = "(c => c.getContext('2d').getImageData(0, 0, c.width, c.height).data.some(v => v))"
    assert page.evaluate(f"{drawn}(document.querySelector('#timing'))")
    assert errors == []
    page.context.close()


def test_cell_view_is_live_at_5_fps_or_more_and_changes(browser: Browser, svc: Service) -> None:
    page, _ = open_page(browser, svc, "viewer")
    wait_js(page, "Number(document.querySelector('#cell').dataset.frames) >= 2", 15.0)
    # Each new frame sets the image's src, and until it decodes the image has no width:
    # a check and a later read can straddle one (two CI runs read 0). Read the width in
    # the same evaluation that sees a decoded frame.
    decoded = "(() => { const i = document.querySelector('#cell'); return i.complete ? i.naturalWidth : 0; })()"
    width = wait_for(lambda: page.evaluate(decoded), what="a decoded cell frame")
    assert width == 640
    first = page.locator("#cell").screenshot()
    _, f0 = counters(page)
    time.sleep(3.0)
    _, f1 = counters(page)
    assert (f1 - f0) / 3.0 >= 5.0, f"{(f1 - f0) / 3.0:.1f} fps"
    second = page.locator("#cell").screenshot()
    assert first != second, "the cell view did not change in 3 s"
    # The same frames over REST, numbered.
    with svc.client("viewer") as c:
        r = c.get("/api/v1/cell.jpg")
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        assert r.content[:2] == b"\xff\xd8"
        seq = int(r.headers["x-frame-seq"])
        r2 = c.get("/api/v1/cell.jpg", params={"after": seq})
        assert int(r2.headers["x-frame-seq"]) > seq and r2.content != r.content
        assert httpx.get(f"{svc.url}/api/v1/cell.jpg").status_code == 401
    page.context.close()


def test_slider_changes_the_priorities_through_rest(browser: Browser, svc: Service, admin: httpx.Client) -> None:
    page, errors = open_page(browser, svc, "operator")
    assert page.is_enabled("#w-safety")
    page.fill("#w-safety", "0.6")  # input + change events, as a drag would fire

    def safety() -> dict[str, float] | None:
        w = admin.get("/api/v1/priorities").json()["weights"]
        return w if abs(w["safety"] - 0.6) < 0.011 else None

    weights = wait_for(safety, what="safety weight 0.6 over REST")
    assert weights is not None  # wait_for returns only a truthy value
    assert abs(sum(weights.values()) - 1.0) < 1e-9
    # The other five shared the remaining 0.4 in their old proportions (equal here).
    assert all(abs(weights[o] - 0.08) < 0.011 for o in OBJ[:5])
    assert page.inner_text("#weight-sum") == "1.00"
    # The page shows the state record's source (the slider's PUT came in as "ui"), not one it derives.
    wait_for(lambda: page.inner_text("#prio-source") == "ui", what="source ui on the page")
    # The audit row is written off the event loop, so it may land just after the weights.
    records = wait_for(
        lambda: admin.get("/api/v1/audit", params={"action": "priorities", "limit": 1}).json()["records"],
        what="the audit record of the change",
    )
    assert records[0]["interface"] == "ui" and records[0]["role"] == "operator"
    assert errors == []
    page.context.close()


def test_context_preset_goes_through_the_api(browser: Browser, svc: Service, admin: httpx.Client) -> None:
    page, _ = open_page(browser, svc, "operator")
    before = admin.get("/api/v1/priorities").json()["weights"]["safety"]
    page.click("#preset-people_present")
    p = wait_for(lambda: (r := admin.get("/api/v1/priorities").json())["context"]["people_present"] and r)
    assert p["source"] == "context" and p["weights"]["safety"] > before
    page.wait_for_selector("#preset-people_present[aria-pressed=true]")
    wait_for(lambda: page.inner_text("#prio-source") == "context", what="source context on the page")
    record = admin.get("/api/v1/audit", params={"action": "context", "limit": 1}).json()["records"][0]
    assert record["interface"] == "ui" and record["new"]["people_present"] is True
    page.context.close()


def test_viewer_cannot_change_anything(browser: Browser, svc: Service, admin: httpx.Client) -> None:
    page, _ = open_page(browser, svc, "viewer")
    before = admin.get("/api/v1/priorities").json()
    for sel in [f"#w-{o}" for o in OBJ] + ["#presets button"]:
        for handle in page.query_selector_all(sel):
            assert handle.is_disabled(), sel
    assert page.is_visible("#readonly-note")
    # Forced: re-enable a slider and move it; the page sends the PUT and shows the refusal.
    page.evaluate("document.querySelector('#w-throughput').disabled = false")
    page.fill("#w-throughput", "0.9")
    assert "Refused (403): viewer may not do this: requires operator" in toast(page)
    # Forced requests with the viewer's key, straight from the page.
    key = svc.key("viewer")
    statuses = page.evaluate(
        """async (key) => {
            const h = {Authorization: `Bearer ${key}`, "Content-Type": "application/json", "x-apo-client": "ui"};
            const go = (m, p, b) => fetch(p, {method: m, headers: h, body: b && JSON.stringify(b)}).then(r => r.status);
            return [await go("PUT", "/api/v1/priorities", {weights: [1, 0, 0, 0, 0, 0]}),
                    await go("POST", "/api/v1/context", {people_present: true}),
                    await go("POST", "/api/v1/policies/p00/pin"),
                    await go("POST", "/api/v1/control/estop")];
        }""",
        key,
    )
    assert statuses == [403, 403, 403, 403]
    # Clicking a Pareto entry as a viewer explains instead of pinning.
    page.click("#pareto-legend .chip >> nth=0")
    assert "pinning needs an operator key" in page.inner_text("#errors")
    time.sleep(0.3)
    after = admin.get("/api/v1/priorities").json()
    assert after == before
    status = admin.get("/api/v1/status").json()
    assert status["pinned"] is None and status["state"] == "running"
    page.context.close()


def test_clicking_a_pareto_entry_pins_it(browser: Browser, svc: Service, admin: httpx.Client) -> None:
    page, _ = open_page(browser, svc, "operator")
    active = admin.get("/api/v1/status").json()["active"]["entry"]
    ids = [e["id"] for e in admin.get("/api/v1/policies").json()["entries"]]
    target = next(i for i in ids if i != active)
    # A point on the target's line where it is the topmost element, then a real mouse click there.
    point = page.evaluate(
        """(id) => {
            const g = document.querySelector(`#pareto g.entry[data-entry="${id}"]`);
            for (const path of g.querySelectorAll("path.hit")) {
                const len = path.getTotalLength(), m = path.getScreenCTM();
                for (let s = 0; s <= 200; s++) {
                    const p = path.getPointAtLength((len * s) / 200);
                    const x = m.a * p.x + m.c * p.y + m.e, y = m.b * p.x + m.d * p.y + m.f;
                    const hit = document.elementFromPoint(x, y);
                    if (hit && hit.closest("g.entry") === g) return [x, y];
                }
            }
            return null;
        }""",
        target,
    )
    assert point is not None, f"no clickable point on {target}'s line"
    page.mouse.click(*point)
    wait_for(lambda: admin.get("/api/v1/policies").json()["pinned"] == target, what=f"{target} pinned")
    wait_for(lambda: admin.get("/api/v1/status").json()["active"]["entry"] == target, what=f"{target} active")
    page.wait_for_selector(f'#pareto g.entry.active.pinned[data-entry="{target}"]')
    record = admin.get("/api/v1/audit", params={"action": "pin", "limit": 1}).json()["records"][0]
    assert record["new"] == target and record["interface"] == "ui"
    page.click("#unpin")
    wait_for(lambda: admin.get("/api/v1/policies").json()["pinned"] is None, what="unpinned")
    page.context.close()


def test_stream_refuses_a_bad_key_and_counts_it(browser: Browser, svc: Service) -> None:
    page = browser.new_page()
    page.goto(svc.url + "/")
    before = svc.metric("apo_rejected_inputs_total", 'interface="ui"')
    closed = page.evaluate(
        """() => new Promise((resolve) => {
            const ws = new WebSocket(`ws://${location.host}/api/v1/stream`);
            ws.onopen = () => ws.send(JSON.stringify({key: "wrong"}));
            ws.onclose = (ev) => resolve([ev.code, ev.reason]);
        })"""
    )
    assert closed == [4401, "unknown API key"]
    assert svc.metric("apo_rejected_inputs_total", 'interface="ui"') == before + 1
    page.context.close()


def test_renderer_metrics_are_exported(svc: Service) -> None:
    with svc.client("viewer") as c:
        text = c.get("/metrics").text
    for name in ("apo_render_seconds_bucket", "apo_render_frames_total", "apo_render_fps", "apo_ui_streams"):
        assert name in text
    assert svc.metric("apo_render_frames_total") > 0


def children(pid: int) -> list[int]:
    """Child processes of `pid`, from /proc."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def test_sigterm_with_the_page_open_stops_cleanly(browser: Browser, tmp_path: Path) -> None:
    service = start_service(tmp_path, make_archive(tmp_path / "archive", 4), dev=True)
    try:
        page, _ = open_page(browser, service, "viewer")
        wait_js(page, "Number(document.querySelector('#cell').dataset.frames) >= 2", 15.0)
        renderers = children(service.proc.pid)
        assert renderers, "no render process while the cell view is live"
        t0 = time.monotonic()
        assert service.stop(signal.SIGTERM) == 0
        assert time.monotonic() - t0 < 4.0  # no wait for the open stream (uvicorn's graceful timeout is 5 s)
        log = service.log()
        assert "service stopped cleanly" in log and "arm at rest: True" in log
        assert "timeout graceful shutdown exceeded" not in log

        # The service waits 2 s for its render process and then kills it; a process at
        # SCHED_IDLE on a busy machine may need a moment more to be reaped.
        def gone() -> bool:
            for pid in renderers:
                try:
                    if "zombie" not in Path(f"/proc/{pid}/status").read_text():
                        return False
                except FileNotFoundError:
                    pass
            return True

        wait_for(gone, timeout=10.0, what="the render process to exit")
        page.context.close()
    finally:
        service.stop(signal.SIGKILL)
