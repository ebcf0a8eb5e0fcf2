"""End to end, with servers of their own: the control token prompt and automatic reconnection."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from test_page import number, poll, text, wait_live

pytestmark = pytest.mark.browser

TOKEN = "lab-token-7f3a"


def test_token_is_asked_once_and_kept_for_the_tab(serve: Callable[..., Any], new_page: Callable[..., Any]) -> None:
    server = serve(token=TOKEN)
    alpha0 = server.api("GET", "/api/sessions/default").json()["alpha"]
    page, errors = new_page()
    page.goto(f"{server.url}/")
    wait_live(page)  # watching needs no token

    dialog = page.locator("#token-dialog")
    page.get_by_test_id("alpha").focus()
    page.keyboard.press("Home")
    dialog.wait_for(state="visible")
    # A wrong token: refused (401), asked again, nothing changed.
    page.get_by_test_id("token-input").fill("wrong")
    page.get_by_test_id("token-ok").click()
    page.wait_for_function("document.getElementById('token-reason').textContent.includes('refused')")
    assert dialog.is_visible()
    assert server.api("GET", "/api/sessions/default").json()["alpha"] == alpha0
    page.get_by_test_id("token-input").fill(TOKEN)
    page.get_by_test_id("token-ok").click()
    poll(lambda: server.api("GET", "/api/sessions/default").json()["alpha"] == 0.0)
    assert not dialog.is_visible()
    assert text(page, "access") == "token set"

    # Kept for the tab: after a reload, changes go through without asking.
    page.reload()
    wait_live(page)
    page.get_by_test_id("alpha").focus()
    page.keyboard.press("End")
    poll(lambda: server.api("GET", "/api/sessions/default").json()["alpha"] == 1.0)
    assert not dialog.is_visible()

    # Another tab has no token: it may watch, its change is refused when the user cancels.
    other, _ = new_page()
    other.goto(f"{server.url}/")
    wait_live(other)
    other.get_by_test_id("pause").click()
    other.locator("#token-dialog").wait_for(state="visible")
    other.get_by_role("button", name="Cancel").click()
    other.locator("#banner").wait_for(state="visible")
    assert "token" in other.locator("#banner").inner_text()
    assert server.api("GET", "/api/sessions/default").json()["paused"] is False
    assert errors.items == []


def test_page_reconnects_after_the_server_restarts(serve: Callable[..., Any], new_page: Callable[..., Any]) -> None:
    server = serve()
    page, _ = new_page()
    page.goto(f"{server.url}/")
    wait_live(page)
    poll(lambda: number(page, "samples-received") > 50)

    server.stop()
    page.wait_for_selector("[data-testid=link][data-state=waiting]", timeout=10_000)
    assert text(page, "link") == "reconnecting"

    restarted = serve(port=server.port, data_dir=server.data_dir)
    assert restarted.port == server.port
    page.wait_for_selector("[data-testid=link][data-state=live]", timeout=30_000)
    n = number(page, "samples-received")
    poll(lambda: number(page, "samples-received") > n + 50, timeout=15)
    assert int(text(page, "reconnects")) >= 1
    # The restarted server's run either continues what the page holds sample for sample (the
    # simulation is deterministic: its backlog overlaps the old one exactly) or is a new stream
    # (a resync); never a fault.
    assert int(text(page, "resyncs")) >= 1
    assert text(page, "stream-faults") == "0 · 0"
    t_before = number(page, "sim-t")
    poll(lambda: number(page, "sim-t") > t_before, timeout=10)
