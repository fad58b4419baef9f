"""/docs and /redoc work offline: every script, stylesheet and icon they load is served by the
service itself, none comes from a CDN."""

import re

import pytest

from tests.test_service import call


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_load_only_local_assets(engine, page):
    r = call(engine, "GET", page)
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    html = r.text
    assert "cdn" not in html.lower() and "https://" not in html and "http://" not in html
    assets = re.findall(r'(?:src|href)="([^"]+)"', html) + re.findall(r"(?:src|href)='([^']+)'", html)
    local = [a for a in assets if a.startswith("/")]
    assert len(local) >= 2, assets
    for asset in local:
        got = call(engine, "GET", asset)
        assert got.status_code == 200 and len(got.content) > 100, asset
    assert call(engine, "GET", "/openapi.json").json()["paths"]["/v1/solve"]
