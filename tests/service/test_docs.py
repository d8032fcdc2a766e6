"""/docs and /redoc work on an air-gapped box: every asset comes from the service, and the pages render."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urljoin, urlsplit

import httpx
import pytest

from tests.service.conftest import Service, make_archive, start_service
from tests.ui.browser import CHROMIUM

PAGES = ("/docs", "/redoc")
#: src= / href= / url(...) / import(...) references in a page.
REFERENCE = re.compile(r"""(?:src|href)\s*=\s*["']([^"']+)["']|url\(\s*["']?([^"')]+)|['"](https?://[^'"]+)['"]""")


@pytest.fixture(scope="module")
def svc(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    tmp = tmp_path_factory.mktemp("docs")
    service = start_service(tmp, make_archive(tmp / "archive", 4), dev=True)
    yield service
    service.stop()


def references(html: str) -> list[str]:
    return [next(g for g in m.groups() if g) for m in REFERENCE.finditer(html)]


@pytest.mark.parametrize("page", PAGES)
def test_page_references_no_external_host(svc: Service, page: str) -> None:
    r = httpx.get(svc.url + page, timeout=10.0)
    assert r.status_code == 200
    refs = references(r.text)
    assert len(refs) >= 2, refs  # the page's script and its favicon at least
    # The browser enforces it too: nothing from another host, whatever the bundles try.
    csp = r.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "https:" not in csp and "*" not in csp
    external = [u for u in refs if urlsplit(urljoin(svc.url + page, u)).netloc != urlsplit(svc.url).netloc]
    assert external == [], f"{page} loads from other hosts: {external}"
    # ...and every asset it names is served here, non-empty.
    for ref in refs:
        asset = httpx.get(urljoin(svc.url + page, ref), timeout=10.0)
        assert asset.status_code == 200 and len(asset.content) > 0, ref


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason=f"{CHROMIUM} is missing (apt-get install -y chromium)")
@pytest.mark.parametrize(("page", "selector"), [("/docs", ".swagger-ui .opblock"), ("/redoc", "[data-section-id]")])
def test_page_renders_in_chromium_without_network(svc: Service, page: str, selector: str, tmp_path: Path) -> None:
    """Chromium with every request to another host aborted: the page still lists the operations."""
    from playwright.sync_api import Request, Route, sync_playwright

    from tests.ui.browser import launch

    own = urlsplit(svc.url).netloc
    blocked: list[str] = []

    def only_own_host(route: Route, request: Request) -> None:
        if urlsplit(request.url).netloc == own:
            route.continue_()
        else:
            blocked.append(request.url)
            route.abort()

    with sync_playwright() as pw:
        browser = launch(pw)
        try:
            context = browser.new_context(offline=False)
            context.route("**/*", only_own_host)
            tab = context.new_page()
            errors: list[str] = []
            tab.on("pageerror", lambda e: errors.append(str(e)))
            refused: list[str] = []  # what the page's CSP stopped before it reached the network
            tab.on("console", lambda m: refused.append(m.text) if "Content Security Policy" in m.text else None)
            tab.goto(svc.url + page, wait_until="networkidle")
            tab.wait_for_selector(selector, timeout=20_000)
            text = tab.inner_text("body")
            tab.screenshot(path=str(tmp_path / f"{page.strip('/')}.png"))
        finally:
            browser.close()
    assert blocked == [], f"{page} tried to reach {blocked}"
    assert errors == []
    # Only ReDoc's sidebar logo (a CDN image it hides when it cannot load) may be refused.
    assert all("cdn.redoc.ly" in m for m in refused), refused
    assert "/api/v1/priorities" in text or "priorities" in text.lower()
    assert "APO-MORL edge service" in text
