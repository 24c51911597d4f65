"""The one HTML template behind the live page and the report, filled either way.

`static/index.html` has three markers: the style, the data and the script. The live page links the
assets (`static/monitor.css`, `static/monitor.js`, served by the app) and carries no data (it comes
over `events`); the report inlines both assets and embeds the run's data, so the file stands alone.
"""

from __future__ import annotations

import json
from pathlib import Path

STATIC = Path(__file__).parent / "static"
STYLE_MARK, DATA_MARK, SCRIPT_MARK = "<!--evfleet:style-->", "<!--evfleet:data-->", "<!--evfleet:script-->"


def asset(name: str) -> str:
    return (STATIC / name).read_text(encoding="utf-8")


def json_for_script(data: object) -> str:
    """JSON that is safe inside a <script> element: no `</script>`, no `<!--` can end or bend it."""
    text = json.dumps(data, separators=(",", ":"), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def _fill(style: str, data: str, script: str) -> str:
    html = asset("index.html")
    for mark in (STYLE_MARK, DATA_MARK, SCRIPT_MARK):
        if html.count(mark) != 1:  # a broken template must fail loudly, not render half a page
            raise RuntimeError(f"static/index.html: marker {mark} not found exactly once")
    return html.replace(STYLE_MARK, style).replace(DATA_MARK, data).replace(SCRIPT_MARK, script)


def live_page(portfolio: bool = False) -> str:
    """The page the web monitor serves: assets by relative URL (so it also works under a path prefix); `portfolio`:
    every site's card and their total (`--site '*'`) instead of one site's figures."""
    mode = "portfolio" if portfolio else "live"
    boot = f'<script id="evfleet-boot" type="application/json">{{"mode":"{mode}","events":"events"}}</script>'
    return _fill('<link rel="stylesheet" href="static/monitor.css">', boot,
                 '<script src="static/monitor.js"></script>')


def inline_page(data: dict) -> str:
    """One self-contained HTML file: the assets inlined, `data` embedded for the script to draw."""
    css, js = asset("monitor.css"), asset("monitor.js")
    if "</style" in css.lower() or "</script" in js.lower():
        raise RuntimeError("an asset contains its own closing tag and cannot be inlined")
    embedded = f'<script id="evfleet-data" type="application/json">{json_for_script(data)}</script>'
    return _fill(f"<style>\n{css}</style>", embedded, f"<script>\n{js}</script>")
