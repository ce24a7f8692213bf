"""Write (or ``--check``) the committed OpenAPI spec: ``python -m autoragdoll.service.openapi_dump``."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.service.app import create_app
from autoragdoll.service.settings import Settings

SPEC_PATH = Path(__file__).resolve().parents[1] / "openapi" / "openapi.json"


def current_spec() -> dict[str, Any]:
    """The app's OpenAPI document (independent of any local data or environment), with the
    PipelineOptions model the upload's ``options`` JSON follows among its schemas."""
    with tempfile.TemporaryDirectory() as tmp:
        spec = create_app(Settings(data_dir=Path(tmp), redis_url=None)).openapi()
    schemas = spec.setdefault("components", {}).setdefault("schemas", {})
    schemas.setdefault("PipelineOptions", PipelineOptions.model_json_schema())
    return spec


def render(spec: dict[str, Any]) -> str:
    return json.dumps(spec, indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--check", action="store_true", help="exit 1 if the file is stale")
    parser.add_argument("--out", type=Path, default=SPEC_PATH)
    args = parser.parse_args(argv)
    text = render(current_spec())
    if args.check:
        stale = not args.out.is_file() or args.out.read_text() != text
        print(f"{args.out} is {'stale' if stale else 'up to date'}")
        return int(stale)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
