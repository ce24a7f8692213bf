"""The dashboard in a real browser: Debian's chromium, headless with software GL
(SwiftShader), driven by Playwright, against ``autoragdoll serve`` (embedded mode, real
worker). Every request that leaves 127.0.0.1 is refused and counted, so the page must work
with no internet. Screenshots go to ``test-output/dashboard/`` (AUTORAGDOLL_TEST_OUTPUT)."""

from __future__ import annotations

import io
import json
import os
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest
from PIL import Image
from service_stack import ApiServer, settings_kwargs

from autoragdoll.pipeline import samples

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
OUTPUT = Path(os.environ.get("AUTORAGDOLL_TEST_OUTPUT",
                             Path(__file__).resolve().parents[2] / "test-output")) / "dashboard"
JOB_TIMEOUT_MS = 180_000
VIEW_TIMEOUT_MS = 60_000
MIN_PIXEL_STD = 8.0  # grey levels: a blank or single-colour canvas is far below


def _missing(reason: str) -> None:
    """Outside CI a missing browser skips (with the reason); in CI it is a failure."""
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (.ci/run installs it)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ApiServer]:
    tmp = tmp_path_factory.mktemp("dashboard")
    data = tmp / "data"
    kwargs = settings_kwargs(data, None, events_poll_s=0.1)
    srv = ApiServer(kwargs, tmp / "serve.log")
    srv.command = [sys.executable, "-m", "autoragdoll.service.serve", "serve", "--port", str(srv.port),
                   "--data-dir", str(data)]
    srv.start()
    try:
        yield srv
    finally:
        srv.stop(graceful=False)  # its data dir is discarded


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("playwright is not installed")
    if not CHROMIUM.is_file():
        _missing(f"no chromium at {CHROMIUM} (Debian package chromium)")
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


class Page:
    """A dashboard tab that refuses every request not to the server, and keeps console errors."""

    def __init__(self, browser: Any, base: str) -> None:
        self.ctx = browser.new_context(viewport={"width": 1400, "height": 900})
        self.page = self.ctx.new_page()
        self.outside: list[str] = []
        self.errors: list[str] = []
        host = urlsplit(base).netloc

        def route(r: Any) -> None:
            url = urlsplit(r.request.url)
            if url.scheme in ("http", "https") and url.netloc != host:
                self.outside.append(r.request.url)
                r.abort()
            else:
                r.continue_()

        self.page.route("**/*", route)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)

    def shot(self, name: str) -> Path:
        OUTPUT.mkdir(parents=True, exist_ok=True)
        path = OUTPUT / f"{name}.png"
        self.page.screenshot(path=str(path))
        return path

    def close(self) -> None:
        self.ctx.close()


@pytest.fixture()
def tab(browser: Any, server: ApiServer) -> Iterator[Page]:
    p = Page(browser, server.url)
    try:
        yield p
    finally:
        p.close()


def _sample_file(tmp: Path, name: str = "humanoid") -> Path:
    path = tmp / f"{name}.glb"
    path.write_bytes(bytes(samples.make(name).mesh.export(file_type="glb")))
    return path


def _canvas_pixels(page: Any) -> np.ndarray:
    png = page.locator("#canvas").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float64)


def _stats(page: Any) -> dict[str, Any]:
    return dict(page.evaluate("window.autoragdoll.viewer.stats()") or {})


def _wait_job(page: Any, filename: str, status: str = "succeeded") -> str:
    """Id of the job row of ``filename`` once it shows ``status``."""
    row = page.locator("#jobs tr.job", has_text=filename).first
    row.locator(f".status.{status}").wait_for(timeout=JOB_TIMEOUT_MS)
    return str(row.get_attribute("id")).removeprefix("job-")


def _open_job(page: Any, job_id: str) -> dict[str, Any]:
    page.locator(f"#job-{job_id}").click()
    page.wait_for_function(f"window.autoragdoll.viewer.stats()?.job === '{job_id}'",
                           timeout=VIEW_TIMEOUT_MS)
    page.wait_for_timeout(500)  # a few frames
    return _stats(page)


def test_upload_through_the_page_and_inspect_the_rig(tab: Page, server: ApiServer,
                                                    tmp_path: Path) -> None:
    page = tab.page
    page.goto(server.url + "/")
    page.wait_for_selector("body[data-ready='1']")
    page.wait_for_selector("#live.sse")  # the job list is fed by the event stream
    page.click("#options-box summary")
    page.check("#opt-debug_images")
    page.select_option("#opt-shape", "capsule")
    page.set_input_files("#files", str(_sample_file(tmp_path)))
    assert "debug_images=true" in page.inner_text("#options-changed")
    job_id = _wait_job(page, "humanoid.glb")
    stats = _open_job(page, job_id)
    with httpx.Client(base_url=server.url) as http:
        job = http.get(f"/v1/jobs/{job_id}").json()
        skeleton = http.get(f"/v1/jobs/{job_id}/artifacts/skeleton.json").json()
        doll = http.get(f"/v1/jobs/{job_id}/artifacts/ragdoll.json").json()
    assert job["options"]["debug_images"] is True and job["options"]["shape"] == "capsule"
    assert stats["skeletonBones"] == stats["joints"] == len(skeleton["joints"])
    assert stats["bodies"] == len(doll["bodies"])
    assert stats["cones"] == len(doll["constraints"])
    tab.shot("01_viewer_all_layers")

    pixels = _canvas_pixels(page)
    assert pixels.std() > MIN_PIXEL_STD, f"canvas looks blank (std {pixels.std():.1f})"
    assert len(np.unique(pixels.reshape(-1, 3) // 16, axis=0)) > 20
    # Each layer draws something: hiding the mesh, then the bodies, changes the picture.
    page.uncheck("#layers input[data-layer=mesh]")
    page.wait_for_timeout(300)
    no_mesh = _canvas_pixels(page)
    assert np.abs(no_mesh - pixels).mean() > 1.0
    tab.shot("02_skeleton_and_bodies")
    page.uncheck("#layers input[data-layer=bodies]")
    page.check("#layers input[data-layer=cones]")
    page.wait_for_timeout(300)
    assert np.abs(_canvas_pixels(page) - no_mesh).mean() > 0.5
    tab.shot("03_skeleton_and_swing_cones")

    # The joint name shows on hover.
    name = skeleton["joints"][len(skeleton["joints"]) // 2]["name"]
    at = page.evaluate(f"window.autoragdoll.viewer.jointScreen({json.dumps(name)})")
    page.mouse.move(at["x"], at["y"])
    page.wait_for_selector("#tooltip:not([hidden])", timeout=5000)
    assert page.inner_text("#tooltip") in {j["name"] for j in skeleton["joints"]}
    tab.shot("04_joint_hover")

    # Timings chart, downloads of every artifact, and the debug images.
    stages = page.locator("#timings .tbar[data-stage]")
    assert stages.count() == len(job["timings"]["stages"])
    links = {a.get_attribute("download") for a in page.locator("#downloads a").all()}
    assert links == {a["name"] for a in job["artifacts"]}
    assert any(n.startswith("debug_") for n in links)
    page.locator("#debug-images img").first.wait_for()
    page.wait_for_function("[...document.querySelectorAll('#debug-images img')]"
                           ".every(i => i.complete && i.naturalWidth > 0)", timeout=10_000)
    page.locator("#details").scroll_into_view_if_needed()
    tab.shot("05_timings_downloads_debug_images")
    assert not tab.outside, f"the page reached outside the server: {tab.outside}"
    assert not tab.errors, tab.errors


def _bone_motion(page: Any, mode: str) -> tuple[float, float]:
    """Animation time advanced and how far the joint markers moved from where they were,
    at most, over 0.6 s of ``mode`` (five looks 0.15 s apart: two looks alone can fall on
    like phases of a looping clip, where the markers are back where they were)."""
    page.check(f"#layers input[name=anim][value={mode}]")
    page.wait_for_timeout(200)
    js = "window.autoragdoll.viewer.model.jointMarkers.children.map(m => m.position.toArray())"
    t0, p0 = _stats(page)["time"], np.array(page.evaluate(js))
    moved = 0.0
    for _ in range(4):
        page.wait_for_timeout(150)
        moved = max(moved, float(np.abs(np.array(page.evaluate(js)) - p0).max()))
    return _stats(page)["time"] - t0, moved


def test_animations_play(tab: Page, server: ApiServer, tmp_path: Path) -> None:
    page = tab.page
    page.goto(server.url + "/")
    page.wait_for_selector("body[data-ready='1']")
    page.set_input_files("#files", str(_sample_file(tmp_path, "quadruped")))
    job_id = _wait_job(page, "quadruped.glb")
    stats = _open_job(page, job_id)
    assert stats["hasTest"]
    dt, moved = _bone_motion(page, "test")
    assert dt > 0.2 and moved > 1e-3
    tab.shot("06_test_animation")
    if stats["hasPreview"]:
        dt, moved = _bone_motion(page, "preview")
        assert dt > 0.2 and moved > 1e-3
        tab.shot("07_physics_preview")
    assert not tab.outside and not tab.errors, (tab.outside, tab.errors)


def test_a_broken_file_shows_its_problem_and_the_others_go_on(tab: Page, server: ApiServer,
                                                              tmp_path: Path) -> None:
    page = tab.page
    page.goto(server.url + "/?poll")  # the polling fallback
    page.wait_for_selector("#live.poll")
    refused = {"broken.glb": b"glTF garbage", "empty.stl": b"", "notes.txt": b"hello"}
    failing = {"broken.obj": b"v 0 0 0\nthis is not a mesh\nf 1 2 9\n"}
    files = []
    for name, data in {**refused, **failing}.items():
        files.append(tmp_path / name)
        files[-1].write_bytes(data)
    files.append(_sample_file(tmp_path, "octopus"))
    page.set_input_files("#files", [str(f) for f in files])
    with httpx.Client(base_url=server.url) as http:
        for name, data in refused.items():  # what the API itself answers for that file
            expected = http.post("/v1/jobs", files={"file": (name, data)}).json()
            row = page.locator("#uploads li.error", has_text=name)
            row.wait_for(timeout=30_000)
            text = row.locator(".problem").inner_text()
            assert expected["title"] in text and expected["detail"] in text, (text, expected)
    # A file the upload check lets through fails in the pipeline: its job error shows too.
    row = page.locator("#uploads li.error", has_text="broken.obj")
    row.wait_for(timeout=JOB_TIMEOUT_MS)
    job_id = str(row.get_attribute("data-job"))
    with httpx.Client(base_url=server.url) as http:
        error = http.get(f"/v1/jobs/{job_id}").json()["error"]
    assert error["title"] in row.inner_text() and error["detail"] in row.inner_text()
    assert page.locator(f"#job-{job_id} .status.failed").count() == 1
    job_id = _wait_job(page, "octopus.glb")
    tab.shot("08_upload_errors_polling")
    # Delete the finished job from the page.
    page.locator(f"#job-{job_id} button.delete").click()
    page.locator(f"#job-{job_id}").wait_for(state="detached", timeout=10_000)
    with httpx.Client(base_url=server.url) as http:
        assert http.get(f"/v1/jobs/{job_id}").status_code == 404
    assert not tab.outside, tab.outside


def test_swagger_ui_is_self_hosted(tab: Page, server: ApiServer) -> None:
    page = tab.page
    page.goto(server.url + "/docs")
    page.wait_for_selector(".swagger-ui .opblock", timeout=30_000)
    assert page.locator(".swagger-ui .opblock").count() >= 8
    tab.shot("09_swagger_ui")
    assert not tab.outside, tab.outside


def test_chromium_present_where_ci_runs() -> None:
    """CI must have what the browser tests need (they would skip silently otherwise)."""
    if not os.environ.get("CI"):
        pytest.skip("only checked in CI")
    assert CHROMIUM.is_file() and shutil.which("blender")


def test_api_key_flow(browser: Any, tmp_path: Path) -> None:
    """With keys, the page asks for one, and with it lists, streams and uploads as that tenant."""
    from autoragdoll.service.settings import Settings
    from autoragdoll.service.tenants import new_key, open_access_store

    data = tmp_path / "data"
    kwargs = settings_kwargs(data, None, events_poll_s=0.1)
    plaintext, record = new_key("studio")
    open_access_store(Settings(**kwargs)).add_key(record)
    srv = ApiServer(kwargs, tmp_path / "serve.log")
    srv.command = [sys.executable, "-m", "autoragdoll.service.serve", "serve", "--port", str(srv.port),
                   "--data-dir", str(data), "--no-worker"]
    srv.start()
    tab = Page(browser, srv.url)
    try:
        page = tab.page
        page.goto(srv.url + "/")
        page.wait_for_selector("#live.key")
        tab.shot("10_api_key_wanted")
        page.fill("#api-key", plaintext)
        page.press("#api-key", "Enter")  # change -> stored, page reloads
        page.wait_for_selector("#live.sse", timeout=20_000)
        page.set_input_files("#files", str(_sample_file(tmp_path)))
        page.locator("#jobs tr.job", has_text="humanoid.glb").wait_for(timeout=30_000)
        with httpx.Client(base_url=srv.url) as http:
            jobs = http.get("/v1/jobs", headers={"Authorization": f"Bearer {plaintext}"}).json()
            assert http.get("/v1/jobs").status_code == 401
        assert [j["filename"] for j in jobs["items"]] == ["humanoid.glb"]
        assert not tab.outside, tab.outside
    finally:
        tab.close()
        srv.stop()
