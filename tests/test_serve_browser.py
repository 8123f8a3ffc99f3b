"""The viewer page in a real headless Chromium (Debian's package): it shows the scene and an
agent, a click on the floor sends that agent a goal, and two screenshots a second apart differ
where the agent is (and not far from it: the scene itself stands still).

Skipped when Chromium is absent, unless ``MOB_REQUIRE_BROWSER=1`` (CI installs it and sets that).
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from hoi_controller.serve.cli import build_server
from tests.cdp_browser import Browser, find_chromium
from tests.serve_support import running_server

BACKGROUND = np.array([0x20, 0x23, 0x2A])  # the page's clear colour


@pytest.fixture(scope="module")
def chromium() -> str:
    path = find_chromium()
    if path is None:
        if os.environ.get("MOB_REQUIRE_BROWSER") == "1":
            pytest.fail("MOB_REQUIRE_BROWSER=1 but no chromium (apt-get install chromium)")
        pytest.skip("chromium not installed")
    return path


@pytest.fixture(scope="module")
def checkpoint(demo_store, tmp_path_factory):
    from hoi_controller.data import load_stats
    from tests.test_rollout import save_policy

    return save_policy(tmp_path_factory.mktemp("browser-policy") / "tiny.pt", load_stats([str(demo_store)]))


def changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a.astype(int) - b.astype(int)).sum(axis=-1) > 40


@pytest.mark.slow
def test_the_page_shows_the_scene_and_an_agent_that_moves_after_a_goal_click(chromium, checkpoint):
    app = build_server(str(checkpoint))
    with running_server(app) as (address, _), Browser(chromium, 800, 600) as page:
        page.goto(f"http://{address}/?preset=floor&agents=1")
        try:
            page.wait_for("window.hoiViewer && window.hoiViewer.frames > 2 && window.hoiViewer.draws > 2", 120)
        except TimeoutError:
            pytest.fail(f"the page never showed frames; page errors: {page.problems()}")
        first = page.screenshot()
        scene = ~np.all(np.abs(first.astype(int) - BACKGROUND) < 12, axis=-1)
        assert scene.mean() > 0.3, "the floor is not drawn"
        page.click(560, 420)  # on the floor, right of and below the agent
        page.wait_for("window.hoiViewer.acked >= 1", 30)
        assert page.evaluate("window.hoiViewer.lastGoal") is not None
        time.sleep(0.5)
        agent = page.evaluate("window.hoiViewer.screenOf(window.hoiViewer.selected)")
        before = page.screenshot()
        time.sleep(1.0)
        after = page.screenshot()
        moved_to = page.evaluate("window.hoiViewer.screenOf(window.hoiViewer.selected)")
    diff = changed(before, after)
    x0, x1 = sorted((agent[0], moved_to[0]))
    y0, y1 = sorted((agent[1], moved_to[1]))
    near = np.zeros(diff.shape, bool)
    near[max(int(y0) - 160, 0):int(y1) + 120, max(int(x0) - 80, 0):int(x1) + 80] = True  # the body about its pelvis
    near[:140, :260] = True  # the status panel's numbers change too
    assert diff[near].sum() > 30, "nothing changed where the agent is"
    assert diff[~near].sum() < 0.01 * (~near).sum(), "the scene changed far from the agent"
