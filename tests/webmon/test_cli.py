"""`evfleet monitor --web` and `evfleet report` on the command line: what they refuse (one line, exit 2,
before anything starts) and what `report` writes (one self-contained HTML file with the run's figures)."""

from __future__ import annotations

import json
import re
import socket

import pytest

from services.webmon.run_report import report_data

pytestmark = pytest.mark.usefixtures("no_token")


@pytest.fixture
def no_token(monkeypatch) -> None:
    monkeypatch.delenv("EVFLEET_MONITOR_TOKEN", raising=False)


@pytest.fixture
def never_serves(monkeypatch) -> None:
    def tripwire(*_a, **_k):
        raise AssertionError("the web monitor started")

    monkeypatch.setattr("services.webmon.app.serve", tripwire)


def one_line(r, *words: str) -> str:
    assert r.code == 2, r
    assert len(r.err_lines) == 1 and "Traceback" not in r.err, r.err
    line = r.err_lines[0]
    assert line.startswith("evfleet: error: ") and all(w in line for w in words), line
    return line


@pytest.mark.parametrize("listen", ["8080", "127.0.0.1:", "127.0.0.1:http", "127.0.0.1:99999", "::1:80", "[::1:80"])
def test_a_bad_listen_is_one_line(listen, cli, never_serves) -> None:
    one_line(cli("monitor", "--web", "--listen", listen), "--listen")


def test_a_port_in_use_is_one_line(cli, never_serves) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        one_line(cli("monitor", "--web", "--listen", f"127.0.0.1:{port}"), f"127.0.0.1:{port}", "in use")


def test_off_loopback_the_page_needs_a_token(cli, never_serves, monkeypatch) -> None:
    one_line(cli("monitor", "--web", "--listen", "0.0.0.0:0"), "EVFLEET_MONITOR_TOKEN", "loopback")
    monkeypatch.setenv("EVFLEET_MONITOR_TOKEN", "short")
    one_line(cli("monitor", "--web", "--listen", "0.0.0.0:0"), "EVFLEET_MONITOR_TOKEN", "16 to 256")


@pytest.mark.parametrize("args", [("--count", "3"), ("--quiet-after", "0"), ("--quiet-after", "nan"),
                                  ("--timeout", "-1")])
def test_web_refuses_what_cannot_be(args, cli, never_serves) -> None:
    one_line(cli("monitor", "--web", "--listen", "127.0.0.1:0", *args), args[0])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A finished 2-day run of 8 EVs (in process: `evfleet simulate`)."""
    from services.cli import main

    out = tmp_path_factory.mktemp("run")
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--case", "load", "--policy", "greedy", "--days", "2", "--evs", "8", "--seed", "4",
              "--out", str(out)])
    assert exc.value.code in (0, None)
    return out


def test_report_errors_are_one_line(tmp_path, cli, run_dir) -> None:
    one_line(cli("report", tmp_path / "nowhere"), "RUN_DIR", "no such directory")
    one_line(cli("report", tmp_path), "RUN_DIR", "no summary.json")
    (tmp_path / "summary.json").write_text("{not json")
    (tmp_path / "trace.csv").write_text("day,step\n")
    one_line(cli("report", tmp_path), "RUN_DIR", "not JSON")
    (tmp_path / "summary.json").write_text(json.dumps({"case": "load", "policy": "x", "per_day": []}))
    one_line(cli("report", tmp_path), "RUN_DIR", "not a run trace")
    one_line(cli("report", run_dir, "--out", tmp_path), "--out", "is a directory")
    (tmp_path / "file").write_text("")
    one_line(cli("report", run_dir, "--out", tmp_path / "file" / "r.html"), "--out")


def test_report_is_one_self_contained_file_with_the_runs_figures(tmp_path, cli, run_dir) -> None:
    target = tmp_path / "r" / "report.html"
    r = cli("report", run_dir, "--out", target)
    assert r.code == 0 and r.out.strip() == f"wrote {target}", r
    html = target.read_text(encoding="utf-8")
    # Nothing is loaded from anywhere: no script or style by URL, no stylesheet link, no CSS import or url().
    assert re.findall(r"<script\b[^>]*\bsrc=", html, re.I) == []
    links = re.findall(r"<link\b[^>]*>", html, re.I)
    assert all('href="data:' in link for link in links), links
    assert "@import" not in html and not re.search(r"url\(\s*['\"]?(https?:)?//", html)
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", html, re.I)
    # The run's own numbers, embedded whole.
    summary = json.loads((run_dir / "summary.json").read_text())
    data = json.loads(re.search(r'<script id="evfleet-data" type="application/json">(.*?)</script>', html,
                                re.S).group(1))
    assert data == report_data(run_dir)
    assert [d["reward"] for d in data["days"]] == [d["reward"] for d in summary["per_day"]]
    assert data["run"]["total"] == summary["total"] and data["signal"] == "reference"
    rows = (run_dir / "trace.csv").read_text().splitlines()[1:]
    assert sum(len(c["points"]) for c in data["charts"]) == len(rows) == 2 * 144
    first = rows[0].split(",")
    assert data["charts"][0]["points"][0]["fleet_kw"] == float(first[3])
    # Default: next to the run.
    r = cli("report", run_dir)
    assert r.code == 0 and (run_dir / "report.html").is_file()


def test_web_with_every_site_serves_the_portfolio_page(cli, monkeypatch) -> None:
    from services.webmon.portfolio import PortfolioState

    seen: dict = {}

    def fake_serve(web, sock, bus, log, wait_forever=True, site=None):
        seen.update(state=web.state, site=site, bus_site=bus.site, loopback=web.loopback_only)
        sock.close()

    monkeypatch.setattr("services.webmon.app.serve", fake_serve)
    r = cli("monitor", "--web", "--site", "*", "--listen", "127.0.0.1:0", "--quiet-after", "4")
    assert r.code == 0, r
    assert isinstance(seen["state"], PortfolioState) and seen["state"].quiet_after_s == 4.0
    assert (seen["site"], seen["bus_site"], seen["loopback"]) == ("*", "portfolio", True)
    assert "every site (the portfolio)" in r.err
