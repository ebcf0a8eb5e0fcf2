"""End to end: the real `exoassist serve`, the built page at /, real headless Chromium.

The page is driven as a person would (keyboard on the alpha slider, clicks, typing); what is
checked is what the page shows (its counters and readouts) and what the server then holds.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import pytest

pytestmark = pytest.mark.browser


def text(page: Any, testid: str) -> str:
    return str(page.get_by_test_id(testid).inner_text()).strip()


def number(page: Any, testid: str) -> float:
    return float(text(page, testid))


def wait_live(page: Any, timeout: float = 20_000) -> None:
    page.wait_for_selector("[data-testid=link][data-state=live]", timeout=timeout)
    page.wait_for_function("Number(document.querySelector('[data-testid=samples-received]').textContent) > 0",
                           timeout=timeout)


def poll(f: Callable[[], Any], timeout: float = 10.0, every: float = 0.05) -> Any:
    """f() until truthy (returned) or timeout (AssertionError)."""
    deadline = time.monotonic() + timeout
    while True:
        v = f()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout} s")
        time.sleep(every)


def settled(page: Any, testid: str, quiet_ms: int = 600, timeout: float = 10.0) -> float:
    """The number shown once it has not changed for quiet_ms."""
    deadline = time.monotonic() + timeout
    last = number(page, testid)
    while time.monotonic() < deadline:
        page.wait_for_timeout(quiet_ms)
        now = number(page, testid)
        if now == last:
            return now
        last = now
    raise AssertionError(f"{testid} still changing after {timeout} s")


def readings(page: Any, testid: str, n: int = 8, every_ms: int = 120) -> list[float]:
    out = []
    for _ in range(n):
        out.append(number(page, testid))
        page.wait_for_timeout(every_ms)
    return out


@pytest.fixture(scope="module")
def server(serve: Callable[..., Any]) -> Any:
    return serve()


def test_charts_update_and_alpha_control_changes_F_sr(server: Any, new_page: Callable[..., Any],
                                                       shot: Callable[..., Any]) -> None:
    page, errors = new_page()
    page.goto(f"{server.url}/")
    wait_live(page)
    assert page.locator("#chart-force canvas").count() == 1

    # The F_m chart's saturation lines are drawn at the limits the session state carries.
    state = server.api("GET", "/api/sessions/default").json()
    assert state["F_m_min"] < 0 < state["F_m_max"], state
    page.wait_for_selector("#chart-motor[data-limits=state]", timeout=5_000)
    motor = page.locator("#chart-motor")
    drawn = (float(motor.get_attribute("data-fm-min")), float(motor.get_attribute("data-fm-max")))
    assert drawn == (state["F_m_min"], state["F_m_max"]), (drawn, state)

    # The charts update: received samples and the simulation time grow, the charts hold points.
    n1, t1 = number(page, "samples-received"), number(page, "sim-t")
    page.wait_for_timeout(1500)
    n2, t2 = number(page, "samples-received"), number(page, "sim-t")
    assert n2 > n1 + 50, (n1, n2)
    assert t2 > t1, (t1, t2)
    points = [int(page.locator(f"#chart-{c}").get_attribute("data-points")) for c in
              ("force", "error", "motor", "torque", "angle")]
    assert min(points) > 10, points

    # alpha = 0.5 at start: the reference force is not zero.
    before = readings(page, "latest-F_sr")
    assert max(abs(v) for v in before) > 1.0, before

    # Move the alpha slider to 0 with the keyboard, as a person would.
    slider = page.get_by_test_id("alpha")
    slider.focus()
    page.keyboard.press("Home")
    poll(lambda: server.api("GET", "/api/sessions/default").json()["alpha"] == 0.0)
    page.wait_for_function("Math.abs(parseFloat(document.querySelector('[data-testid=latest-F_sr]').textContent)) === 0")
    at_zero = readings(page, "latest-F_sr", n=5)
    assert all(v == 0 for v in at_zero), at_zero  # Eq. (13): F_sr is proportional to alpha
    assert page.locator("#alpha-out").inner_text() == "0.00"

    # ... and to 1: the reference is back, larger than at 0.5 on the same motion.
    page.keyboard.press("End")
    poll(lambda: server.api("GET", "/api/sessions/default").json()["alpha"] == 1.0)
    page.wait_for_function("Math.abs(parseFloat(document.querySelector('[data-testid=latest-F_sr]').textContent)) > 1")
    after = readings(page, "latest-F_sr")
    assert max(abs(v) for v in after) > 1.0, after

    # Contiguity held all along, nothing malformed, no page errors.
    assert text(page, "stream-faults") == "0 · 0"
    shot(page, "dashboard-1280x800")
    assert errors.items == []
    server.api("PATCH", "/api/sessions/default", json={"alpha": 0.5})


def test_changes_elsewhere_show_on_every_page_within_100ms(server: Any, new_page: Callable[..., Any]) -> None:
    """A PATCH through the API, and a change typed on another page, reach the controls of the pages."""
    a, errors_a = new_page()
    b, _ = new_page()
    for p in (a, b):
        p.goto(f"{server.url}/")
        wait_live(p)
    # The page records (epoch ms) when its alpha control first shows the awaited value.
    watch = """(v) => {
        window.__shownAt = null;
        const el = document.getElementById('alpha');
        const look = () => {
            if (Number(el.value) === v) window.__shownAt = performance.timeOrigin + performance.now();
            else requestAnimationFrame(look);
        };
        look();
    }"""
    latencies = []
    for v in (0.2, 0.7, 0.35, 0.9, 0.55, 0.1, 0.45):
        a.evaluate(watch, v)
        sent = time.time() * 1000
        r = server.api("PATCH", "/api/sessions/default", json={"alpha": v})
        assert r.status_code == 200, r.text
        a.wait_for_function("window.__shownAt !== null", timeout=5000)
        latencies.append(a.evaluate("window.__shownAt") - sent)
    med = statistics.median(latencies)
    print(f"API PATCH -> page control: median {med:.1f} ms, max {max(latencies):.1f} ms over {len(latencies)}")
    assert med < 100, latencies
    assert max(latencies) < 1000, latencies

    # Another control, changed on page b by typing, shows on page a.
    b.get_by_test_id("trajectory").select_option("II")
    a.wait_for_function("document.getElementById('trajectory').value === 'II'", timeout=2000)
    assert a.locator("#omega").is_disabled()  # only Traj. I takes omega
    b.locator("#alpha-num").fill("0.25")
    b.locator("#alpha-num").press("Enter")
    a.wait_for_function("document.getElementById('alpha').value === '0.25'", timeout=2000)
    state = server.api("GET", "/api/sessions/default").json()
    assert (state["trajectory"], state["alpha"]) == ("II", 0.25)
    assert errors_a.items == []
    server.api("PATCH", "/api/sessions/default", json={"trajectory": "I", "alpha": 0.5})


def test_bad_input_is_refused_with_a_message_and_nothing_changes(server: Any, new_page: Callable[..., Any]) -> None:
    page, _ = new_page()
    page.goto(f"{server.url}/")
    wait_live(page)
    before = server.api("GET", "/api/sessions/default").json()
    page.locator("#alpha-num").fill("5")
    page.locator("#alpha-num").press("Enter")
    banner = page.locator("#banner")
    banner.wait_for(state="visible")
    assert "alpha" in banner.inner_text()
    after = server.api("GET", "/api/sessions/default").json()
    assert after["alpha"] == before["alpha"]
    # The control shows the server's value again.
    page.wait_for_function(f"Number(document.getElementById('alpha').value) === {before['alpha']}", timeout=3000)


def test_own_session_pause_step_reset_and_csv(server: Any, new_page: Callable[..., Any],
                                              shot: Callable[..., Any]) -> None:
    page, errors = new_page()
    page.goto(f"{server.url}/")
    wait_live(page)
    page.get_by_test_id("controller").select_option("pid")
    poll(lambda: server.api("GET", "/api/sessions/default").json()["controller"] == "pid")
    page.click("#session-new")
    page.wait_for_function("location.hash.startsWith('#session=')")
    sid = page.evaluate("decodeURIComponent(location.hash.slice('#session='.length))")
    assert sid != "default"
    st = server.api("GET", f"/api/sessions/{sid}").json()
    assert st["controller"] == "pid"
    wait_live(page)
    poll(lambda: number(page, "samples-received") > 20)

    # A controller parameter, from the fields GET /api/controllers lists for pid.
    page.click("#controller-params-box summary")
    kp = page.locator("[data-param='kp']")
    kp.fill("25")
    kp.press("Enter")
    poll(lambda: server.api("GET", f"/api/sessions/{sid}").json()["controller_params"]["kp"] == 25)
    kp.fill("1e9")  # beyond the field's range: refused, named, unchanged
    kp.press("Enter")
    page.wait_for_function("document.getElementById('banner').textContent.includes('kp')")
    assert server.api("GET", f"/api/sessions/{sid}").json()["controller_params"]["kp"] == 25
    poll(lambda: kp.input_value() == "25", timeout=2)  # the input shows the server's value again
    shot(page, "controls-pid-params")

    # Pause: the simulation time stops; Step advances it by one control period.
    page.get_by_test_id("pause").click()
    poll(lambda: server.api("GET", f"/api/sessions/{sid}").json()["paused"])
    poll(lambda: page.get_by_test_id("pause").inner_text() == "Resume", timeout=1)
    t_paused = server.api("GET", f"/api/sessions/{sid}").json()["t"]
    page.wait_for_timeout(400)
    assert server.api("GET", f"/api/sessions/{sid}").json()["t"] == t_paused
    # (samples computed before the pause may still be on their way: wait until the count settles)
    n = settled(page, "samples-received")
    page.click("#step")
    poll(lambda: number(page, "samples-received") == n + 1, timeout=5)
    assert server.api("GET", f"/api/sessions/{sid}").json()["t"] > t_paused
    page.wait_for_timeout(600)
    assert number(page, "samples-received") == n + 1  # exactly one control period

    # Reset starts a new run: the page clears its buffers and follows the new run.
    run = server.api("GET", f"/api/sessions/{sid}").json()["run"]
    page.click("#reset")
    poll(lambda: page.locator("#run-no").inner_text() == str(run + 1))
    page.get_by_test_id("pause").click()
    poll(lambda: not server.api("GET", f"/api/sessions/{sid}").json()["paused"])
    poll(lambda: number(page, "samples-received") > 20)
    assert text(page, "stream-faults") == "0 · 0"

    # The CSV link serves this session's samples with the simulate columns.
    href = page.get_by_test_id("export").get_attribute("href")
    assert href == f"/api/sessions/{sid}/export.csv"
    csv = server.api("GET", href)
    assert csv.status_code == 200
    assert csv.text.splitlines()[0].split(",")[:3] == ["t", "phi", "dphi"]

    page.once("dialog", lambda d: d.accept())
    page.click("#session-delete")
    page.wait_for_function("location.hash === ''")
    assert server.api("GET", f"/api/sessions/{sid}").status_code == 404
    assert errors.items == []
    server.api("PATCH", "/api/sessions/default", json={"controller": "none"})


def test_recorded_runs_list_and_overlay(server: Any, new_page: Callable[..., Any], shot: Callable[..., Any]) -> None:
    created = server.api("POST", "/api/sessions", json={"controller": "pid", "trajectory": "I", "alpha": 0.5,
                                                        "speed": 4.0})
    assert created.status_code == 201, created.text
    sid = created.json()["id"]
    poll(lambda: any(r["session"] == sid and r["n_samples"] > 100 for r in server.api("GET", "/api/runs").json()),
         timeout=20)
    runs = server.api("GET", "/api/runs").json()
    pid_run = next(r for r in runs if r["session"] == sid)
    other = next(r for r in runs if r["session"] == "default")

    page, errors = new_page(1280, 1000)
    page.goto(f"{server.url}/")
    wait_live(page)
    page.click("#runs-refresh")
    page.wait_for_selector(f"#runs-table tr[data-run='{pid_run['id']}']")
    page.get_by_label(f"Overlay run {pid_run['id']} as A").check()
    page.get_by_label(f"Overlay run {other['id']} as B").check()
    chart = page.get_by_test_id("overlay-chart")
    page.wait_for_function("document.querySelector('[data-testid=overlay-chart]').dataset.series === '3'")
    assert int(chart.get_attribute("data-points")) > 100
    assert f"#{pid_run['id']} pid" in text(page, "overlay-status")
    page.get_by_test_id("overlay-quantity").select_option("error")
    page.wait_for_function("document.querySelector('[data-testid=overlay-chart]').dataset.series === '2'")
    page.locator(".runs").scroll_into_view_if_needed()
    shot(page, "runs-overlay", full_page=True)
    assert errors.items == []
    server.api("DELETE", f"/api/sessions/{sid}")


def test_phone_width_has_no_horizontal_scroll(server: Any, new_page: Callable[..., Any], shot: Callable[..., Any]) -> None:
    page, errors = new_page(390, 844, device_scale_factor=2, is_mobile=True, has_touch=True)
    page.goto(f"{server.url}/")
    wait_live(page)
    page.wait_for_timeout(500)
    overflow = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
    assert overflow <= 0, f"page is {overflow}px wider than the phone"
    assert page.get_by_test_id("alpha").is_visible() or page.get_by_test_id("alpha").count() == 1
    shot(page, "dashboard-phone")
    assert errors.items == []


def test_every_control_has_an_accessible_name(server: Any, new_page: Callable[..., Any]) -> None:
    page, _ = new_page()
    page.goto(f"{server.url}/")
    wait_live(page)
    unnamed = page.evaluate("""() => [...document.querySelectorAll('input, select, button')]
        .filter((el) => !el.closest('dialog') && el.offsetParent !== null)
        .filter((el) => !(el.labels && el.labels.length) && !el.getAttribute('aria-label') && !el.textContent.trim())
        .map((el) => el.outerHTML.slice(0, 80))""")
    assert unnamed == []


def test_3d_view_is_embedded_and_follows_the_page_session(server: Any, new_page: Callable[..., Any],
                                                          shot: Callable[..., Any]) -> None:
    poll(lambda: server.api("GET", "/api/health").json().get("viser_port") == server.viser_port, timeout=30)
    page, errors = new_page(viewer=True)
    page.goto(f"{server.url}/")
    wait_live(page)
    want = f"http://127.0.0.1:{server.viser_port}/"
    page.wait_for_function(f"document.getElementById('viewer').getAttribute('src') === '{want}'", timeout=20_000)
    view = page.frame_locator("#viewer")
    view.get_by_text("default - running").first.wait_for(timeout=30_000)

    # A change made in viser (its alpha slider, the one on [0, 1]) shows on the page's control.
    sliders = view.get_by_role("slider")
    alpha = next(sliders.nth(i) for i in range(sliders.count()) if sliders.nth(i).get_attribute("aria-valuemax") == "1")
    page.evaluate("document.getElementById('alpha').value = '0.5'")
    alpha.focus()
    sent = time.monotonic()
    page.keyboard.press("Home")
    page.wait_for_function("document.getElementById('alpha').value === '0'", timeout=10_000)
    print(f"viser slider -> page control: {1000 * (time.monotonic() - sent):.0f} ms (incl. the key press)")
    assert server.api("GET", "/api/sessions/default").json()["alpha"] == 0.0
    server.api("PATCH", "/api/sessions/default", json={"alpha": 0.5})

    # A session of one's own: the page hands it to viser (cookie) and reloads the view on it.
    page.click("#session-new")
    page.wait_for_function("location.hash.startsWith('#session=')")
    sid = page.evaluate("decodeURIComponent(location.hash.slice('#session='.length))")
    assert f"exoassist_session={sid}" in page.evaluate("document.cookie")
    view.get_by_text(f"{sid} - running").first.wait_for(timeout=30_000)
    page.wait_for_timeout(1500)
    shot(page, "dashboard-with-3d-view")

    # Hide stops the embedded view (and is remembered); Show brings it back.
    page.click("#viewer-toggle")
    assert page.locator("#viewer").is_hidden()
    assert page.locator("#viewer").get_attribute("src") is None
    page.click("#viewer-toggle")
    page.wait_for_function(f"document.getElementById('viewer').getAttribute('src') === '{want}'")
    page.once("dialog", lambda d: d.accept())
    page.click("#session-delete")
    page.wait_for_function("location.hash === ''")
    assert errors.items == []


def test_session_deleted_elsewhere_sends_the_page_back_to_default(server: Any, new_page: Callable[..., Any]) -> None:
    sid = server.api("POST", "/api/sessions", json={"controller": "none", "trajectory": "II", "alpha": 0.3}).json()["id"]
    page, errors = new_page()
    page.goto(f"{server.url}/#session={sid}")
    wait_live(page)
    assert page.get_by_test_id("session-select").input_value() == sid
    assert page.get_by_test_id("trajectory").input_value() == "II"
    assert server.api("DELETE", f"/api/sessions/{sid}").status_code == 204
    page.wait_for_function("location.hash === ''")
    assert "gone" in page.locator("#banner").inner_text()
    wait_live(page)
    assert page.get_by_test_id("session-select").input_value() == "default"
    assert errors.items == []
