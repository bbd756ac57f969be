"""``hophy web``: the operator view's server as a real process over real store files, its
HTTP API against the CLI (``hophy query --json``, ``hophy sql``), the secret, and the page in
a real browser (Debian's chromium through chromium-driver and Selenium).

Browser tests skip, saying why, where no chromium or chromium-driver is installed
(``.ci/run`` installs them).  Screenshots go to ``results/web-screenshots/`` (or
``$HOPHY_WEB_SCREENSHOTS``).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

from helpers import read_json_line, stop_process

ROOT = Path(__file__).resolve().parents[1]
SHOTS = Path(os.environ.get("HOPHY_WEB_SCREENSHOTS", ROOT / "results" / "web-screenshots"))
MARKUP = '<img src=x id=pwn onerror="window.__pwned=1">'
PAIRS = (((20, 30), (380, 340)), ((60, 300), (330, 40)))  # X,Y = column,row


# -- processes and HTTP ---------------------------------------------------------------------------

def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hophy.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@contextlib.contextmanager
def web_server(store: Path | str, *args: str, timeout_s: float = 60) -> Iterator[dict]:
    """``hophy web STORE --port 0 --json ARGS`` running; yields its ready line (``url`` …)."""
    proc = _spawn("web", str(store), "--port", "0", "--json", *args)
    try:
        ready = read_json_line(proc, timeout_s)
        ready["proc"] = proc
        ready["base"] = ready["url"].split("?")[0]
        yield ready
    finally:
        stop_process(proc)


@contextlib.contextmanager
def service(store: Path, endpoint: str) -> Iterator[dict]:
    proc = _spawn("serve", str(store), "--listen", endpoint, "--json")
    try:
        ready = read_json_line(proc, 60)
        ready["proc"] = proc
        yield ready
    finally:
        stop_process(proc)


def http(url: str, *, body: Any = None, headers: dict[str, str] | None = None,
         method: str | None = None, raw: bytes | None = None) -> tuple[int, dict, bytes]:
    """(status, headers, body) of one request; HTTP errors are returned, not raised."""
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    h = dict(headers or {})
    if body is not None:
        h.setdefault("Content-Type", "application/json")
    req = urllib.request.Request(url, data=data, headers=h, method=method)

    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *a: Any, **k: Any) -> None:
            return None

    opener = urllib.request.build_opener(NoRedirect)
    try:
        with opener.open(req, timeout=120) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers), exc.read()


def get_json(url: str, **kw: Any) -> tuple[int, Any]:
    status, _h, data = http(url, **kw)
    return status, json.loads(data)


def cli_json(*args: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "hophy.cli", *args, "--json"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def same_route(a: dict, b: dict) -> None:
    """Equal as ``hophy query --json`` objects: the same fields and the same route and
    figures.  How the search went (``query_ms``, ``expansions``, ``stats``) depends on the
    planner's state: the view's planner is long-lived and has cost tiles scored by earlier
    queries, where the command starts afresh, so it may search the whole grid where a new
    planner uses a corridor (both certified)."""
    assert set(a) == set(b), set(a) ^ set(b)
    for k in a:
        if k in ("query_ms", "expansions", "stats"):
            continue
        assert a[k] == b[k], k
    assert a["stats"].get("certified") == b["stats"].get("certified")


def test_the_page_files_ship_as_package_data():
    import fnmatch
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    assert "hophy.web" in cfg["packages"]
    globs = cfg["package-data"]["hophy.web"]
    files = sorted(p.relative_to(ROOT / "hophy" / "web").as_posix()
                   for p in (ROOT / "hophy" / "web" / "static").iterdir())
    assert {"static/index.html", "static/app.js", "static/style.css"} <= set(files)
    for f in files:
        assert any(fnmatch.fnmatch(f, g) for g in globs), f"{f} is not in package-data"
    from hophy.web.app import STATIC_FILES

    assert {f"static/{n}" for n in STATIC_FILES} | {"static/index.html"} == set(files)


# -- the command ------------------------------------------------------------------------------------

def test_help_and_refusals_say_what_to_do(tmp_path, catalog_store):
    from click.testing import CliRunner

    from hophy.cli import main

    r = CliRunner().invoke(main, ["web", "--help"])
    assert r.exit_code == 0 and "--connect" in r.output and "secret" in r.output
    r = CliRunner().invoke(main, ["web", str(tmp_path / "none.duckdb"), "--port", "0"])
    assert r.exit_code == 2 and "does not exist" in r.output and "hophy build" in r.output
    r = CliRunner().invoke(main, ["web", str(catalog_store), "--port", "0", "--token", "short"])
    assert r.exit_code == 2 and "at least 8 characters" in r.output
    r = CliRunner().invoke(main, ["web", str(catalog_store), "--port", "0", "--map", "x"])
    assert r.exit_code == 2 and "need --connect" in r.output
    r = CliRunner().invoke(main, ["web", str(catalog_store), "--host", "no.such.host.invalid"])
    assert r.exit_code == 2 and "not an address of this machine" in r.output
    from hophy_store.bus_config import free_tcp_endpoint

    r = CliRunner().invoke(main, ["web", str(catalog_store), "--port", "0", "--connect",
                                  free_tcp_endpoint(), "--timeout", "1"])
    assert r.exit_code == 2 and "hophy serve" in r.output, r.output


def test_route_api_is_the_object_hophy_query_prints(catalog_store):
    with web_server(catalog_store) as w:
        base = w["base"]
        assert w["mode"] == "file" and not w["secret"]
        for (sx, sy), (gx, gy) in PAIRS:
            status, got = get_json(f"{base}api/route?start={sx},{sy}&goal={gx},{gy}&agent=jackal")
            assert status == 200, got
            want = cli_json("query", str(catalog_store), "--start", f"{sx},{sy}",
                            "--goal", f"{gx},{gy}", "--agent", "jackal")
            same_route(got, want)
            assert got["status"] == "EXACT" and got["path_cells"][0] == [sy, sx]
        # a baseline beside it, and another agent
        status, prm = get_json(f"{base}api/route?start=20,30&goal=380,340&agent=jackal&method=prm")
        want = cli_json("query", str(catalog_store), "--start", "20,30", "--goal", "380,340",
                        "--method", "prm")
        assert status == 200 and prm["status"] == "FEASIBLE" and prm["cost"] == want["cost"]
        status, wh = get_json(f"{base}api/route?start=20,30&goal=380,340&agent=warthog")
        assert status == 200 and wh["agent"] == "warthog"
        # refusals name the problem
        for query, code, words in (
                ("start=a,b&goal=1,2&agent=jackal", 400, "start"),
                ("start=1,2&agent=jackal", 400, "goal=X,Y"),
                ("start=1,2&goal=3,4", 400, "agent=NAME"),
                ("start=1,2&goal=3,4&agent=nobody", 404, "known agents"),
                ("start=1,2&goal=3,4&agent=jackal&method=dijkstra", 400, "unknown method"),
                ("start=1,2&goal=3,4&agent=jackal&colour=red", 400, "unknown parameter"),
                ("start=-5,2&goal=3,4&agent=jackal", 200, "outside")):
            status, out = get_json(f"{base}api/route?{query}")
            assert status == code, (query, out)
            assert words in json.dumps(out), (query, out)


def test_file_mode_images_sql_and_read_only_refusal(catalog_store):
    from PIL import Image

    from agents.render import layer_image, map_layers
    from hophy_store.store import open_store

    with open_store(catalog_store) as s:
        layers = map_layers(s)
        n_classes = s.sql("SELECT count(*) AS n FROM landcover_classes").to_pylist()[0]["n"]
    h, w = layers.grid.shape
    with web_server(catalog_store) as web:
        base = web["base"]
        status, headers, page = http(base)
        assert status == 200 and b'id="map"' in page
        assert "script-src 'self'" in headers["content-security-policy"]
        assert b"http://" not in page and b"https://" not in page  # nothing from elsewhere
        for name in ("app.js", "style.css"):
            status, _h, data = http(f"{base}static/{name}")
            assert status == 200 and b"http://" not in data and b"https://" not in data
            assert b"innerHTML" not in data
        assert http(f"{base}static/../pyproject.toml")[0] == 404
        assert http(f"{base}static/secret.txt")[0] == 404

        status, _h, data = http(f"{base}api/layer/landcover.png")
        img = np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"))
        want, stride = layer_image(layers, "landcover")
        assert stride == 1 and img.shape == (h, w, 4)
        assert np.array_equal(img[..., 3] > 0, layers.valid)
        assert np.abs(img.astype(int) - np.round(want * 255)).max() <= 1
        status, _h, data = http(f"{base}api/layer/gsnodes.png")
        gs = np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"))
        k = gs.shape[0] // h
        assert k >= 1 and gs.shape[:2] == (h * k, w * k)
        ids = layers.node_of_cell
        r, c = np.argwhere(ids[:, 1:] != ids[:, :-1])[0]  # the left edge of cell (r, c + 1)
        assert gs[r * k, (c + 1) * k, 3] > 0
        status, _h, data = http(f"{base}api/layer/blocked.png")
        blocked = np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"))
        assert blocked.shape == (h, w, 4) and blocked[..., 3].max() == 0  # nothing blocked yet
        assert http(f"{base}api/layer/roads.png")[0] == 404

        # SQL: the service's refusals and limits
        status, out = get_json(f"{base}api/sql", body={"sql": "SELECT count(*) AS n FROM "
                                                               "landcover_classes"})
        assert status == 200 and out["columns"] == ["n"] and out["rows"] == [[n_classes]]
        for sql, code, words in (("DELETE FROM changelog", 403, "only SELECT"),
                                 ("SELECT 1; SELECT 2", 403, "one statement"),
                                 ("SELECT * FROM read_csv('/etc/passwd')", 403, "disabled"),
                                 ("SELECT * FROM range(20000)", 400, "more than 10000 rows")):
            status, out = get_json(f"{base}api/sql", body={"sql": sql})
            assert status == code and words in out["message"], (sql, out)
        status, out = get_json(f"{base}api/sql", body={"query": "SELECT 1"})
        assert status == 400 and "SELECT" in out["message"]

        # operator actions need a service
        status, out = get_json(f"{base}api/update", body={"op": "clear"})
        assert status == 403 and "hophy serve" in out["message"] and "--connect" in out["message"]
    with open_store(catalog_store) as s:
        assert s.seq() == 0


def test_a_secret_guards_the_api_off_loopback(catalog_store):
    with web_server(catalog_store, "--host", "0.0.0.0") as w:
        assert w["secret"] and w["generated_secret"]
        token = w["url"].split("?token=")[1]
        assert len(token) >= 16
        base = w["base"]
        status, _h, page = http(base)  # the page itself loads, and asks for the secret
        assert status == 200 and b'id="login"' in page
        for path, body in (("api/info", None), ("api/events", None), ("api/changes", None),
                           ("api/layer/landcover.png", None),
                           ("api/route?start=20,30&goal=380,340&agent=jackal", None),
                           ("api/update", {"op": "clear"}), ("api/sql", {"sql": "SELECT 1"})):
            status, _h, data = http(base + path, body=body)
            assert status == 401, path
            assert b"secret" in data
            status, _h, data = http(base + path, body=body,
                                    headers={"Authorization": "Bearer wrong-secret"})
            assert status == 401, path
        auth = {"Authorization": f"Bearer {token}"}
        assert http(f"{base}api/info", headers=auth)[0] == 200
        status, out = get_json(f"{base}api/sql", body={"sql": "SELECT 42 AS x"}, headers=auth)
        assert status == 200 and out["rows"] == [[42]]
        # the page's own way in: ?token= sets an HttpOnly cookie and drops it from the address
        assert http(f"{base}?token=wrong-secret")[0] == 401
        status, headers, _ = http(f"{base}?token={token}")
        assert status == 303 and headers["location"] == "/"
        cookie = headers["set-cookie"]
        assert "httponly" in cookie.lower() and "samesite=strict" in cookie.lower()
        jar = {"Cookie": cookie.split(";")[0]}
        assert http(f"{base}api/info", headers=jar)[0] == 200
        # the live feed with the secret
        req = urllib.request.Request(f"{base}api/events", headers=auth)
        with urllib.request.urlopen(req, timeout=30) as r:
            assert r.headers["content-type"].startswith("text/event-stream")
            assert r.readline().strip() == b"event: hello"
            assert json.loads(r.readline().decode().removeprefix("data: "))["map"] == "gardiner"


def test_on_loopback_foreign_hosts_and_cross_site_posts_are_refused(catalog_store):
    with web_server(catalog_store) as w:
        base = w["base"]
        port = base.rsplit(":", 1)[1].strip("/")
        assert http(f"{base}api/info")[0] == 200
        assert http(f"{base}api/info", headers={"Host": f"localhost:{port}"})[0] == 200
        status, _h, data = http(f"{base}api/info", headers={"Host": f"evil.example:{port}"})
        assert status == 403 and b"loopback" in data
        status, _h, data = http(f"{base}api/sql", raw=b'{"sql": "SELECT 1"}',
                                headers={"Content-Type": "text/plain"})
        assert status == 415
        status, _h, data = http(f"{base}api/sql", body={"sql": "SELECT 1"},
                                headers={"Origin": "http://evil.example"})
        assert status == 403
        status, _h, data = http(f"{base}api/sql", body={"sql": "SELECT 1"},
                                headers={"Origin": f"http://127.0.0.1:{port}"})
        assert status == 200
        status, _h, data = http(f"{base}api/sql", raw=b"x" * 300_000,
                                headers={"Content-Type": "application/json"})
        assert status == 400 and b"over the limit" in data


def test_mission_from_the_api_matches_hophy_mission(catalog_store):
    with web_server(catalog_store) as w:
        status, out = get_json(f"{w['base']}api/mission",
                               body={"team": "jackal:1,warthog:1", "tasks": 4, "seed": 3})
        assert status == 200, out
        want = cli_json("mission", str(catalog_store), "--agents", "jackal:1,warthog:1",
                        "--random", "4", "--seed", "3", "--runs", "3")
        assert out["makespan_s"] == pytest.approx(want["makespan_s"], rel=1e-9)
        assert out["tasks_rc"] == want["tasks_rc"]
        assert [a["tasks"] for a in out["agents"]] == [a["tasks"] for a in want["agents"]]
        assert len(out["paths_rc"]) == 2
        for a, path in zip(out["agents"], out["paths_rc"]):
            assert path[0] == a["depot_rc"] and len(path) == a["route_cells"]
        assert get_json(f"{w['base']}api/mission")[1]["mission"]["makespan_s"] == out["makespan_s"]
        status, refused = get_json(f"{w['base']}api/mission/drive", body={})
        assert status == 403 and "--connect" in refused["message"]
        status, bad = get_json(f"{w['base']}api/mission", body={"team": "jackal:9", "tasks": 4})
        assert status == 400 and "at most" in bad["message"]
        status, bad = get_json(f"{w['base']}api/mission", body={"tasks": 500})
        assert status == 400 and "hophy mission" in bad["message"]


def test_actions_through_the_service_and_a_relabel_redraws_the_map(store_path):
    from PIL import Image

    from agents.render import layer_image, map_layers
    from hophy_store.bus_config import free_tcp_endpoint
    from hophy_store.store import open_store

    ep = free_tcp_endpoint()
    box = [[100, 100], [160, 100], [160, 150], [100, 150]]  # x, y = column, row
    with service(store_path, ep), web_server(store_path, "--connect", ep) as w:
        base = w["base"]
        status, info = get_json(f"{base}api/info")
        assert info["mode"] == "bus" and info["writable"] and info["connected"]
        version = info["version"]
        for body, words in (({"op": "block"}, "needs ['area']"),
                            ({"op": "rain", "level": "heavy"}, "heavy"),
                            ({"op": "paint"}, "'op' must be one of"),
                            ({"op": "block", "area_cells": [[1, 2], [3, 4]]}, "at least three"),
                            ({"op": "block", "area_cells": box, "colour": "red"}, "unknown key")):
            status, out = get_json(f"{base}api/update", body=body)
            assert status == 400 and words in out["message"], (body, out)
        status, out = get_json(f"{base}api/update", body={"op": "block", "area_cells": box})
        assert status == 200 and out["seq"] == 1 and out["via"] == "service", out
        assert out["cells"] == 60 * 50  # the drawn box, cell for cell
        status, out = get_json(f"{base}api/update", body={"op": "relabel", "landcover": "barren",
                                                          "area_cells": box})
        assert status == 200 and out["seq"] == 2 and out["kind"] == "relabel", out
        assert out["cells"] > 1000  # most of the box was not barren before
        wait(lambda: get_json(f"{base}api/info")[1]["seq"] == 2, 30, "the view at seq 2")
        assert get_json(f"{base}api/info")[1]["version"] > version
        status, out = get_json(f"{base}api/sql", body={"sql": "SELECT seq, operator FROM changelog "
                                                               "ORDER BY seq"})
        assert out["rows"] == [[0, "build"], [1, "block"], [2, "relabel"]]
        status, out = get_json(f"{base}api/sql", body={"sql": "DROP TABLE changelog"})
        assert status == 403 and "only SELECT" in out["message"]
        _s, _h, shown = http(f"{base}api/layer/landcover.png")
        _s, _h, blocked = http(f"{base}api/layer/blocked.png")
    with open_store(store_path) as s:  # the file the service wrote, read afresh
        want, _ = layer_image(map_layers(s), "landcover")
        ids = s.blocked_cell_ids()
    img = np.asarray(Image.open(io.BytesIO(shown)).convert("RGBA")).astype(int)
    assert np.abs(img - np.round(want * 255)).max() <= 1
    b = np.asarray(Image.open(io.BytesIO(blocked)).convert("RGBA"))[..., 3].reshape(-1) > 0
    assert np.array_equal(np.flatnonzero(b), ids) and ids.size == 60 * 50


# -- the browser ------------------------------------------------------------------------------------

def _browser_or_skip() -> tuple[str, str]:
    try:
        import selenium  # noqa: F401
    except ImportError:
        pytest.skip("selenium is not installed (pip install -e '.[test]')")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not chromium or not driver:
        pytest.skip("no chromium / chromium-driver on this machine "
                    "(apt-get install -y chromium chromium-driver; .ci/run does)")
    return chromium, driver


@pytest.fixture(scope="module")
def browser():
    chromium, driver = _browser_or_skip()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
              "--window-size=1400,900", "--no-first-run", "--disable-extensions",
              "--disable-background-networking", "--disable-component-update"):
        opts.add_argument(a)
    try:
        d = webdriver.Chrome(service=Service(driver), options=opts)
    except Exception as exc:  # noqa: BLE001 - a browser that cannot start here
        pytest.skip(f"chromium did not start under chromium-driver: {exc}")
    d.set_page_load_timeout(60)
    SHOTS.mkdir(parents=True, exist_ok=True)
    try:
        yield d
    finally:
        d.quit()


def wait(fn: Any, timeout_s: float = 60, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = fn()
        if v:
            return v
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def open_page(d: Any, url: str) -> None:
    d.get(url)
    wait(lambda: d.execute_script("return document.body.dataset.ready") == "1", 30, "the page")
    wait(lambda: d.execute_script("return !!(window.hophy.state.images.landcover)"), 30,
         "the land-cover image")
    d.execute_script("for (const x of document.querySelectorAll('details')) x.open = true;")


def click_cell(d: Any, col: float, row: float) -> None:
    """A real mouse click on the map canvas where cell (col, row)'s centre is drawn."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    canvas = d.find_element(By.ID, "map")
    _x, _y, px, py, w, h = d.execute_script(
        "return window.hophy.cellToClient(arguments[0], arguments[1])", col, row)
    ActionChains(d).move_to_element_with_offset(canvas, px - w / 2, py - h / 2).click().perform()
    time.sleep(0.15)


def text(d: Any, css: str) -> str:
    from selenium.webdriver.common.by import By

    return " ".join(e.text for e in d.find_elements(By.CSS_SELECTOR, css))


def route_cost_shown(d: Any, after: str | None = None) -> tuple[str, dict]:
    wait(lambda: d.execute_script("return document.getElementById('route-msg').dataset.done")
         not in (None, after), 120, "the route")
    return text(d, "#route-rows tr[data-method=hophy] td[data-field=cost]"), \
        d.execute_script("return window.hophy.state.lastRoute")


def _blocked_cells(base: str) -> np.ndarray:
    """(row, col) of the blocked cells, read back through the view's SQL."""
    status, out = get_json(f"{base}api/sql", body={"sql": "SELECT cell_id FROM blocked_cells"})
    assert status == 200, out
    ids = np.array([r[0] for r in out["rows"]], dtype=np.int64)
    width = get_json(f"{base}api/info")[1]["width"]
    return np.stack(np.divmod(ids, width), axis=1)


def screenshot(d: Any, name: str) -> Path:
    path = SHOTS / f"{name}.png"
    d.save_screenshot(str(path))
    assert path.stat().st_size > 10_000
    return path


def test_browser_click_two_points_and_see_the_route_of_hophy_query(browser, catalog_store):
    d = browser
    with web_server(catalog_store) as w:
        open_page(d, w["url"])
        assert text(d, "#map-name") == "gardiner"
        (sx, sy), (gx, gy) = PAIRS[0]
        click_cell(d, sx, sy)
        click_cell(d, gx, gy)
        shown, route = route_cost_shown(d)
        want = cli_json("query", str(catalog_store), "--start", f"{sx},{sy}", "--goal",
                        f"{gx},{gy}", "--agent", "jackal")
        assert route["cost"] == want["cost"] and route["path_cells"] == want["path_cells"]
        assert shown == f"{want['cost']:.3f}"
        assert text(d, "#start-pt") == f"{sx},{sy}" and text(d, "#goal-pt") == f"{gx},{gy}"
        # lon/lat under the cursor, against the grid's own transform of that cell's centre
        from selenium.webdriver.common.action_chains import ActionChains
        from selenium.webdriver.common.by import By

        from hophy_store.grid import from_lonlat
        from hophy_store.store import open_store

        with open_store(catalog_store) as s:
            g = s.grid
        canvas = d.find_element(By.ID, "map")
        for col, row in ((137, 211), (5, 360), (390, 3)):
            _x, _y, px, py, cw, ch = d.execute_script(
                "return window.hophy.cellToClient(arguments[0], arguments[1])", col, row)
            ActionChains(d).move_to_element_with_offset(canvas, px - cw / 2, py - ch / 2).perform()
            shown = wait(lambda: text(d, "#cursor"), 10, "the cursor read-out").split()
            assert shown[0] == "lon" and shown[2] == "lat" and shown[4] == "cell", shown
            c, r = (int(v) for v in shown[5].split(","))
            assert abs(c - col) <= 1 and abs(r - row) <= 1  # where the pointer landed
            # the lon/lat shown lies in the cell shown (to the read-out's 5 decimals)
            xy = from_lonlat(g.crs, np.array([[float(shown[1]), float(shown[3])]]))
            fr, fc = g.map_to_rc(xy[:, 0], xy[:, 1])
            assert r - 0.1 <= fr[0] <= r + 1.1 and c - 0.1 <= fc[0] <= c + 1.1, (fr, fc, r, c)
        # a baseline drawn beside it
        from selenium.webdriver.support.ui import Select

        done = d.execute_script("return document.getElementById('route-msg').dataset.done")
        Select(d.find_element(By.ID, "baseline")).select_by_value("prm")
        route_cost_shown(d, after=done)
        assert "prm" in text(d, "#route-rows tr[data-method=prm]")
        # an action on a read-only file is refused, with what to do
        d.find_element(By.ID, "act-clear-all").click()
        wait(lambda: "refused" in text(d, "#action-msg"), 30, "the refusal")
        assert "hophy serve" in text(d, "#action-msg") and "--connect" in text(d, "#action-msg")
        d.find_element(By.ID, "show-gsnodes").click()
        time.sleep(0.5)
        screenshot(d, "route_file_mode")


def test_browser_escapes_names_sql_results_and_errors(browser, tmp_path, gardiner_terrain,
                                                       gardiner_hierarchy):
    from agents.vehicles import load_catalog
    from hophy_store.store import create_store
    from selenium.webdriver.common.by import By

    d = browser
    store = tmp_path / "markup.duckdb"
    create_store(store, gardiner_terrain, gardiner_hierarchy, list(load_catalog().values()),
                 map_name=MARKUP)
    with web_server(store) as w:
        open_page(d, w["url"])
        assert text(d, "#map-name") == MARKUP  # shown as text
        sql = d.find_element(By.ID, "sql")
        sql.clear()
        sql.send_keys(f"SELECT '{MARKUP}' AS \"<b id=col>c</b>\", map_name FROM maps")
        d.find_element(By.ID, "sql-run").click()
        wait(lambda: "row" in text(d, "#sql-msg"), 30, "the SQL result")
        assert text(d, "#sql-table th") .startswith("<b id=col>c</b>")
        assert text(d, "#sql-table td").count(MARKUP) == 2
        sql.clear()
        sql.send_keys(f"SELECT {MARKUP}")
        d.find_element(By.ID, "sql-run").click()
        wait(lambda: "refused" in text(d, "#sql-msg"), 30, "the SQL error")
        assert "<img" in text(d, "#sql-msg")
        assert d.execute_script("return document.querySelectorAll('#pwn, #col, b#col').length") == 0
        assert d.execute_script("return window.__pwned === undefined")
        screenshot(d, "escaping")


def test_browser_live_feed_shows_a_change_set_of_hophy_update_and_the_bus_banner(
        browser, store_path):
    from hophy_store.bus import FrameKind, Keys, encode_frame
    from hophy_store.bus_config import BusConfig, free_tcp_endpoint

    d = browser
    ep = free_tcp_endpoint()
    with service(store_path, ep) as svc, web_server(store_path, "--connect", ep) as w:
        assert w["mode"] == "bus"
        open_page(d, w["url"])
        assert "following" in text(d, "#mode")
        wait(lambda: text(d, "#feed-state") == "feed: live", 30, "the live feed")
        out = subprocess.run([sys.executable, "-m", "hophy.cli", "update", str(store_path), "rain",
                              "--level", "light", "--connect", ep, "--json"], cwd=ROOT,
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        seq = json.loads(out.stdout)["seq"]
        item = f'#changes li[data-seq="{seq}"]'
        wait(lambda: text(d, item), 30, "the change set in the feed")
        assert f"seq {seq}" in text(d, item) and "rain" in text(d, item)
        assert d.execute_script(f"return document.querySelector('{item}').className") == "fresh"
        assert text(d, "#seq") == str(seq)
        # an agent status from the bus whose name holds markup is shown as text
        with BusConfig(connect=(ep,)).open_session() as session:
            key = f"{Keys('gardiner').root}/agents/x/status"
            status = {"agent": MARKUP, "vehicle": "<b>v</b>", "seq": seq, "queries": 0}
            session.put(key, encode_frame(FrameKind.AGENT_STATUS, seq, json.dumps(status).encode()))
            wait(lambda: MARKUP in text(d, "#agents"), 30, "the agent's status")
        assert d.execute_script("return document.querySelectorAll('#pwn').length") == 0
        assert d.execute_script("return window.__pwned === undefined")
        screenshot(d, "live_change_set")
        # the bus lost, and back
        stop_process(svc["proc"])
        wait(lambda: d.execute_script("return document.getElementById('banner').dataset.kind")
             == "lost", 30, "the lost banner")
        assert "lost" in text(d, "#banner")
        screenshot(d, "bus_lost")
        with service(store_path, ep):
            wait(lambda: d.execute_script("return document.getElementById('banner').dataset.kind")
                 == "back", 60, "the back banner")
            assert "back" in text(d, "#banner")


def test_browser_blockage_drawn_on_the_page_changes_the_agents_route(browser, store_path,
                                                                     tmp_path):
    from selenium.webdriver.common.by import By

    from hophy_store.bus_config import free_tcp_endpoint

    d = browser
    ep = free_tcp_endpoint()
    (sx, sy), (gx, gy) = PAIRS[0]
    # the agent drives this route (an executor), publishing its progress
    drive = cli_json("query", str(store_path), "--start", f"{sx},{sy}", "--goal", f"{gx},{gy}")
    route_file = tmp_path / "route.json"
    route_file.write_text(json.dumps({"cells": drive["path_cells"]}))
    with service(store_path, ep):
        agent = _spawn("agent", "--connect", ep, "--map", "gardiner", "--agent", "jackal",
                       "--route", str(route_file), "--sim-rate", "20", "--json")
        try:
            read_json_line(agent, 120)
            with web_server(store_path, "--connect", ep) as w:
                open_page(d, w["url"])
                wait(lambda: "jackal" in text(d, "#agents"), 30, "the agent's status")
                wait(lambda: "m to go" in text(d, "#agents"), 30, "the agent's progress")
                cell = d.execute_script("return window.hophy.state.agents.jackal.progress.cell")
                assert cell in drive["path_cells"]
                click_cell(d, sx, sy)
                click_cell(d, gx, gy)
                shown, before = route_cost_shown(d)
                assert before["status"] == "EXACT" and before["process"] == "jackal"
                # a box across the middle of the route
                mid = before["path_cells"][len(before["path_cells"]) // 2]
                r, c = mid
                d.find_element(By.CSS_SELECTOR, "input[name=tool][value=area]").click()
                for x, y in ((c - 25, r - 25), (c + 25, r - 25), (c + 25, r + 25),
                             (c - 25, r + 25)):
                    click_cell(d, x, y)
                assert "4 corners" in text(d, "#area-info")
                done = d.execute_script("return document.getElementById('route-msg').dataset.done")
                d.find_element(By.ID, "act-block").click()
                wait(lambda: "block" in text(d, "#action-msg"), 60, "the change set summary")
                seq = int(d.execute_script("return document.getElementById('action-msg').dataset.seq"))
                shown, after = route_cost_shown(d, after=done)
                assert after["seq"] >= seq and after["cost"] > before["cost"]
                assert after["path_cells"] != before["path_cells"]
                assert list(mid) not in after["path_cells"]
                want = cli_json("query", str(store_path), "--start", f"{sx},{sy}", "--goal",
                                f"{gx},{gy}", "--agent", "jackal", "--connect", ep)
                assert want["seq"] == seq and want["cost"] == after["cost"]
                assert shown == f"{after['cost']:.3f}"
                wait(lambda: text(d, f'#changes li[data-seq="{seq}"]'), 30, "the change set")
                # the executor replanned the rest of its drive around the blockage too
                wait(lambda: list(mid) not in (d.execute_script(
                    "return window.hophy.state.agents.jackal.route") or [list(mid)]), 60,
                     "the agent's replanned route")
                screenshot(d, "blockage_replanned")
                # a small mission planned on the page and handed to the agent's executor
                team = d.find_element(By.ID, "m-team")
                team.clear()
                team.send_keys("jackal:1")
                tasks = d.find_element(By.ID, "m-tasks")
                tasks.clear()
                tasks.send_keys("2")
                d.find_element(By.ID, "m-plan").click()
                wait(lambda: d.execute_script(
                    "return document.getElementById('mission-msg').dataset.makespan"), 120,
                     "the mission plan")
                plan = d.execute_script("return window.hophy.state.mission")
                assert plan["seq"] == seq and len(plan["paths_rc"]) == 1
                blocked = set(map(tuple, _blocked_cells(w["base"])))
                assert not blocked & set(map(tuple, plan["paths_rc"][0]))
                d.find_element(By.ID, "m-drive").click()
                wait(lambda: d.execute_script(
                    "return document.getElementById('mission-msg').dataset.driven") == "1", 60,
                     "the routes handed over")
                assert "jackal1 → jackal: driving" in text(d, "#mission-msg")
                wait(lambda: d.execute_script("return window.hophy.state.agents.jackal.route")
                     == plan["paths_rc"][0], 30, "the agent driving the mission route")
                screenshot(d, "mission_driven")
        finally:
            stop_process(agent)


@pytest.mark.slow
def test_browser_plans_a_mission(browser, catalog_store):
    from selenium.webdriver.common.by import By

    d = browser
    with web_server(catalog_store) as w:
        open_page(d, w["url"])
        d.find_element(By.ID, "m-plan").click()
        wait(lambda: d.execute_script(
            "return document.getElementById('mission-msg').dataset.makespan"), 120, "the plan")
        makespan = float(d.execute_script(
            "return document.getElementById('mission-msg').dataset.makespan"))
        want = cli_json("mission", str(catalog_store), "--agents", "jackal:1,warthog:1",
                        "--random", "4", "--seed", "0", "--runs", "3")
        assert makespan == pytest.approx(want["makespan_s"], rel=1e-9)
        assert "makespan" in text(d, "#mission-msg")
        assert len(d.find_elements(By.CSS_SELECTOR, "#mission-rows tr")) == 2
        screenshot(d, "mission")
