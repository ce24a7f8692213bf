"""The dashboard and /docs are served from the package with no outside URL, the vendored
libraries are the pinned versions with their licences, and a build installs them all."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from fastapi.testclient import TestClient

from autoragdoll.service.api.routes.ui import STATIC_DIR

REPO = Path(__file__).resolve().parents[2]
PINNED = {"three": "0.187.0", "swagger-ui-dist": "5.36.0"}
OUR_FILES = ("index.html", "app.js", "viewer.js", "style.css")
URL = re.compile(r"""(?:src|href)=["']([^"']+)["']|from\s+["']([^"']+)["']|import\(["']([^"']+)["']""")


def _local_refs(text: str) -> set[str]:
    return {next(g for g in m.groups() if g) for m in URL.finditer(text)}


def test_dashboard_page_and_every_file_it_loads_are_served(api: TestClient) -> None:
    r = api.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    imports = dict(re.findall(r'"(three(?:/addons/)?)":\s*"([^"]+)"', html))
    assert imports == {"three": "/static/vendor/three/three.module.js",
                       "three/addons/": "/static/vendor/three/addons/"}
    for name in OUR_FILES:
        text = (STATIC_DIR / name).read_text()
        assert "http://" not in text and "https://" not in text, f"{name} names an outside URL"
    wanted = {"/static/vendor/three/three.module.js", "/static/vendor/three/three.core.js"}
    for ref in _local_refs(html) | _local_refs((STATIC_DIR / "app.js").read_text()) | \
            _local_refs((STATIC_DIR / "viewer.js").read_text()):
        if ref.startswith("data:") or ref.startswith("/docs") or ref.startswith("/v1"):
            continue
        if ref.startswith("three/addons/"):
            ref = "/static/vendor/three/addons/" + ref.removeprefix("three/addons/")
        elif ref == "three":
            ref = imports["three"]
        elif ref.startswith("./"):
            ref = "/static/" + ref[2:]
        wanted.add(ref)
    for ref in sorted(wanted):
        got = api.get(ref)
        assert got.status_code == 200 and got.content, ref
    # the addons' own relative imports resolve too
    for addon in (STATIC_DIR / "vendor" / "three" / "addons").rglob("*.js"):
        code = "\n".join(ln for ln in addon.read_text().splitlines()
                         if ln.startswith(("import", "} from", "export")))
        for ref in _local_refs(code):
            if ref.startswith("."):
                assert (addon.parent / ref).resolve().is_file(), (addon, ref)
            else:
                assert ref == "three", (addon, ref)


def test_swagger_ui_is_self_hosted_and_redoc_is_off(api: TestClient) -> None:
    html = api.get("/docs").text
    assert "https://" not in html and "http://" not in html
    refs = _local_refs(html) | set(re.findall(r"url: '([^']+)'", html))
    assert "/static/vendor/swagger-ui/swagger-ui-bundle.js" in refs
    assert "/static/vendor/swagger-ui/swagger-ui.css" in refs
    for ref in refs:
        assert api.get(ref).status_code == 200, ref
    assert api.get("/docs/oauth2-redirect").status_code == 200
    assert api.get("/redoc").status_code == 404
    assert api.get("/openapi.json").json()["paths"]["/v1/events"]


def test_vendored_versions_and_licences() -> None:
    vendor = STATIC_DIR / "vendor"
    assert "const REVISION = '187';" in (vendor / "three" / "three.core.js").read_text()
    bundle = (vendor / "swagger-ui" / "swagger-ui-bundle.js").read_text()
    assert f'"{PINNED["swagger-ui-dist"]}"' in bundle or PINNED["swagger-ui-dist"] in bundle
    assert "MIT License" in (vendor / "three" / "LICENSE").read_text()
    assert "Apache License" in (vendor / "swagger-ui" / "LICENSE").read_text()
    readme = (vendor / "README.md").read_text()
    for name, version in PINNED.items():
        assert f"| {name} | {version} |" in readme


def test_options_schema_endpoint_is_the_pipeline_options_model(api: TestClient) -> None:
    from autoragdoll.pipeline.options import PipelineOptions

    assert api.get("/v1/schemas/pipeline-options").json() == PipelineOptions.model_json_schema()


def test_a_build_installs_the_dashboard_files(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-c", "import setuptools; setuptools.setup()", "-q",
                           "build_py", "--build-lib", str(tmp_path / "lib")],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    built = tmp_path / "lib" / "autoragdoll" / "service" / "static"
    source = {p.relative_to(STATIC_DIR) for p in STATIC_DIR.rglob("*") if p.is_file()}
    assert source and source == {p.relative_to(built) for p in built.rglob("*") if p.is_file()}
