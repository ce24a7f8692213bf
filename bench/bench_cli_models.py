"""Every real model through ``autoragdoll rig``, as a user runs it: success, peak RSS, time.

Run from the repository root: ``python -m bench.bench_cli_models [--models ../shared/models]
[--autoragdoll PATH]``. Each model runs in its own ``autoragdoll rig`` process (the console
script on PATH, or the one given, e.g. a fresh venv's; ``--hide-embree`` runs this Python's
CLI with ``embreex`` hidden instead). Prints one row per model: exit
status, vertices, wall and CPU seconds of the process (start-up included), pipeline seconds
(timings.json), peak RSS of that process
and microseconds per vertex; then the success count, the largest peak RSS and the median
time per vertex.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FORMATS = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")
DEFAULT_MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"


HIDE_EMBREE = ("import sys; sys.modules['embreex'] = None; "
               "from autoragdoll.service.cli import main; raise SystemExit(main())")


def _rig(cmd: list[str], model: Path, out: Path) -> tuple[int, float, float, float, str]:
    """Exit status, wall seconds, CPU seconds (start-up included), peak RSS (MB) and the
    last stderr line of one run."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([*cmd, "rig", str(model), "-o", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    tail = err.strip().splitlines()[-1] if err.strip() else ""
    return proc.returncode, wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0, tail


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=Path, default=DEFAULT_MODELS)
    ap.add_argument("--autoragdoll", default=shutil.which("autoragdoll") or "autoragdoll")
    ap.add_argument("--json", type=Path, help="also write the rows to this file")
    ap.add_argument("--hide-embree", action="store_true",
                    help="run the CLI with embreex hidden (the fallback ray backend)")
    args = ap.parse_args()
    cmd = [sys.executable, "-c", HIDE_EMBREE] if args.hide_embree else [args.autoragdoll]
    models = sorted(p for p in args.models.iterdir() if p.suffix.lower() in FORMATS)
    if not models:
        raise SystemExit(f"no models in {args.models}")
    print(f"{'model':24s} {'exit':>4s} {'verts':>7s} {'wall s':>7s} {'cpu s':>7s} {'pipe s':>7s} "
          f"{'peakMB':>7s} {'us/vert':>8s}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for model in models:
            out = Path(tmp) / model.stem
            code, wall, cpu, peak, tail = _rig(cmd, model, out)
            verts, pipe = 0, float("nan")
            if code == 0:
                diag = json.loads((out / "diagnostics.json").read_text())
                verts = int(diag["vertices"])
                pipe = float(json.loads((out / "timings.json").read_text())["total"])
            per = 1e6 * pipe / verts if verts else float("nan")
            print(f"{model.name:24s} {code:4d} {verts:7d} {wall:7.2f} {cpu:7.2f} {pipe:7.2f} {peak:7.0f} "
                  f"{per:8.1f}" + (f"  {tail[:80]}" if code else ""), flush=True)
            rows.append({"model": model.name, "exit": code, "vertices": verts, "wall": wall, "cpu": cpu,
                         "pipeline": pipe, "peak_mb": peak, "us_per_vertex": per})
    ok = [r for r in rows if r["exit"] == 0]
    print(f"succeeded {len(ok)} of {len(rows)}; largest peak RSS "
          f"{max(r['peak_mb'] for r in rows):.0f} MB; median us/vertex "
          f"{statistics.median(r['us_per_vertex'] for r in ok) if ok else float('nan'):.1f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
