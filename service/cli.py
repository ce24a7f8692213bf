"""The ``autoragdoll`` command line: ``sample`` and ``rig`` here, ``serve``, ``worker`` and
``submit`` from :mod:`autoragdoll.service.serve`."""

from __future__ import annotations

import argparse
import importlib.util
import sys
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from pydantic_core import PydanticUndefined

from autoragdoll.pipeline.errors import PipelineError
from autoragdoll.pipeline.options import PipelineOptions
from autoragdoll.service.atomic import write_atomic


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    parser = _parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except PipelineError as exc:
        print(f"autoragdoll: error: {exc.code}: {exc.detail}", file=sys.stderr)
        return 2
    except ValidationError as exc:
        print(f"autoragdoll: error: {describe(exc)}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        msg = " ".join(str(exc).split())
        print(f"autoragdoll: error: {msg}", file=sys.stderr)
        return 2


DESCRIPTION = ("Rig any mesh automatically: a skeleton, skin weights and a physics ragdoll, "
               "written as a rigged glTF, ragdoll.json and a MuJoCo model. Rig one file here "
               "(rig), or run the REST service (serve) and send it many (submit).")
# Metavars of option values by type (argparse would show OPT_<NAME>).
METAVARS: dict[Any, str] = {int: "N", float: "X", str: "TEXT", Path: "PATH"}


class DefaultsFormatter(argparse.HelpFormatter):
    """Help text that ends with the option's default, when it has a meaningful one (and the
    help does not already say what it is, e.g. taken from a secret in the environment)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if ("%(default)" in text or "default:" in text or not action.option_strings
                or default in (None, False, argparse.SUPPRESS)):
            return text
        return f"{text} (default: %(default)s)"


def describe(exc: ValidationError) -> str:
    """One line per ValidationError, without pydantic's documentation links."""
    parts = []
    for e in exc.errors(include_url=False):
        loc = ".".join(str(x) for x in e.get("loc", ()))
        parts.append(f"{loc}: {e['msg']}" if loc else str(e["msg"]))
    return f"invalid options: {'; '.join(parts)}"


def options_json(text: str) -> dict[str, Any]:
    """The ``--options`` JSON object, validated as PipelineOptions (only the keys given)."""
    opts = PipelineOptions.model_validate_json(text)
    return opts.model_dump(mode="json", include=opts.model_fields_set)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="autoragdoll", description=DESCRIPTION)
    sub = p.add_subparsers(title="commands")
    s = sub.add_parser(
        "sample", help="write a procedural sample figure (GLB, OBJ, STL, PLY, OFF)",
        description="Write a procedural sample figure; the output's extension picks the format.",
        formatter_class=DefaultsFormatter)
    s.add_argument("name", choices=_sample_names(), help="which figure")
    s.add_argument("-o", "--output", required=True, type=Path, metavar="FILE",
                   help="file to write (.glb, .obj, .stl, .ply or .off)")
    s.add_argument("--segments", type=int, default=24, metavar="N",
                   help="sphere resolution (vertex count)")
    s.set_defaults(func=_cmd_sample)
    r = sub.add_parser(
        "rig", help="rig a mesh: skeleton, skin, ragdoll and timings into OUTDIR",
        description="Rig one mesh file and write rigged.glb, ragdoll.json, ragdoll.xml, "
                    "skeleton.json, timings.json and diagnostics.json into OUTDIR.",
        formatter_class=DefaultsFormatter)
    r.add_argument("input", type=Path, help="mesh file (glb, gltf, obj, stl, ply or off)")
    r.add_argument("-o", "--outdir", required=True, type=Path, metavar="OUTDIR",
                   help="output directory (created if missing)")
    add_option_flags(r)
    r.set_defaults(func=_cmd_rig)
    t = sub.add_parser("retarget", help="play a humanoid clip from CLIP.glb on the humanoid "
                       "rig RIG.glb (e.g. a rigged.glb), written to OUT.glb")
    t.add_argument("clip", type=Path, help="GLB with a humanoid rig and its animations")
    t.add_argument("rig", type=Path, help="GLB with the humanoid rig to animate")
    t.add_argument("-o", "--output", required=True, type=Path)
    t.add_argument("--clip-name", default=None, help="animation to take (default: the first)")
    t.set_defaults(func=_cmd_retarget)
    if importlib.util.find_spec("autoragdoll.service.serve") is None:
        return p
    from autoragdoll.service import keys_cli, serve

    serve.add_serve_parser(sub)
    serve.add_worker_parser(sub)
    serve.add_submit_parser(sub)
    keys_cli.add_keys_parser(sub)
    return p


def _sample_names() -> list[str]:
    from autoragdoll.pipeline import samples

    return list(samples.NAMES)


def add_option_flags(parser: argparse.ArgumentParser) -> None:
    """One flag per PipelineOptions field (``--shape``, ``--total-mass``, ...)."""
    g = parser.add_argument_group("pipeline options (same model as the API's 'options')")
    for name, field in PipelineOptions.model_fields.items():
        flag = "--" + name.replace("_", "-")
        default = "unset" if field.default in (None, PydanticUndefined) else field.default
        kw: dict[str, Any] = {"dest": f"opt_{name}", "default": None,
                              "help": f"{field.description} (default: {default})"}
        ann = field.annotation
        args = typing.get_args(ann)
        if typing.get_origin(ann) is typing.Literal:
            kw["choices"] = list(args)
        elif ann is bool:
            kw["action"] = argparse.BooleanOptionalAction
        else:
            if isinstance(ann, types.UnionType) or typing.get_origin(ann) is typing.Union:
                ann = next(a for a in args if a is not type(None))
            kw["type"], kw["metavar"] = ann, METAVARS.get(ann, "VALUE")
        g.add_argument(flag, **kw)
    g.add_argument("--options", dest="options_json", default=None, metavar="JSON",
                   help="options as a JSON object (the flags override it)")


def options_from_args(args: argparse.Namespace) -> PipelineOptions:
    """Build the options model from ``--options`` JSON and the per-field flags."""
    base = PipelineOptions.model_validate_json(args.options_json) if args.options_json else None
    data = base.model_dump() if base else {}
    for name in PipelineOptions.model_fields:
        v = getattr(args, f"opt_{name}", None)
        if v is not None:
            data[name] = v
    return PipelineOptions.model_validate(data)


def _cmd_sample(args: argparse.Namespace) -> int:
    from autoragdoll.pipeline import samples

    sample = samples.make(args.name, segments=args.segments)
    ext = args.output.suffix.lower().lstrip(".") or "glb"
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_bytes(sample.mesh.export(file_type=ext))
    print(f"wrote {args.output} ({len(sample.mesh.vertices)} vertices)")
    return 0


def _cmd_rig(args: argparse.Namespace) -> int:
    from autoragdoll.pipeline.orchestrator import MeshSource, run_pipeline

    opts = options_from_args(args)
    path: Path = args.input
    if not path.is_file():
        raise OSError(f"no such file: {path}")
    data = path.read_bytes()
    result = run_pipeline(MeshSource(data, path.suffix.lower().lstrip(".")), opts)
    out: Path = args.outdir
    out.mkdir(parents=True, exist_ok=True)
    from autoragdoll.pipeline.render import DEBUG_PREFIX

    for name, blob in result.artifacts.items():
        if name.startswith(DEBUG_PREFIX):  # the stage pictures go to OUTDIR/debug/<stage>.png
            (out / "debug").mkdir(exist_ok=True)
            write_atomic(out / "debug" / name.removeprefix(DEBUG_PREFIX), blob)
        else:
            write_atomic(out / name, blob)
    if opts.debug_images:  # and as SVG beside them
        from autoragdoll.pipeline import render

        render.render_all(result, out / "debug", png=False)
    t = result.timings["total"]
    print(f"rigged {path.name}: {len(result.skeleton.names)} joints, "
          f"{len(result.ragdoll.bodies)} bodies, {t:.2f} s -> {out}")
    return 0


def _cmd_retarget(args: argparse.Namespace) -> int:
    from autoragdoll.pipeline.retarget import retarget

    for path in (args.clip, args.rig):
        if not path.is_file():
            raise OSError(f"no such file: {path}")
    out = retarget(args.clip.read_bytes(), args.rig.read_bytes(), clip=args.clip_name)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.output, out)
    print(f"retargeted {args.clip_name or 'the first clip'} of {args.clip.name} onto "
          f"{args.rig.name} -> {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
