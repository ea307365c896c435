"""``vimex bench``: run one of the benchmark scripts in the repository's benchmarks/ folder."""

from __future__ import annotations

import argparse
import ast
import os
import subprocess
import sys
from pathlib import Path

HELP = "run a benchmark script from benchmarks/ (vimex bench --list shows them)"

DESCRIPTION = """\
Run a benchmark script of the source checkout's benchmarks/ folder with this Python, passing
every argument after NAME to it. Results are printed as Markdown tables and saved under
benchmarks/results/. The folder is not installed with the package: run from a source checkout,
or point VIMEX_BENCHMARKS at it.

Benchmarks: backbone, ot, topk, global_search, store_build, particles, engine, grasp_sim.

examples:
  vimex bench --list
  vimex bench engine
  vimex bench grasp_sim --split heldout --referee physics --gripper franka_hand
  vimex bench topk --sizes 2000 --queries 2
"""

ENV = "VIMEX_BENCHMARKS"


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help=HELP, description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--list", action="store_true", help="list the benchmarks and what each measures")
    p.add_argument("name", nargs="?", metavar="NAME", help="benchmark to run (a file benchmarks/NAME.py)")
    p.add_argument("bench_args", nargs=argparse.REMAINDER, metavar="ARGS", help="arguments for the benchmark script")
    p.set_defaults(func=run)


def benchmarks_dir() -> Path:
    """The benchmarks/ folder: $VIMEX_BENCHMARKS, else next to the vimex_jax package (a source
    checkout), else ./benchmarks. Raises FileFormatError when none exists."""
    from vimex_jax.errors import FileFormatError

    env = os.environ.get(ENV)
    if env:
        d = Path(env).expanduser()
        if not d.is_dir():
            raise FileFormatError(f"${ENV}={env}: not a directory")
        return d
    import vimex_jax

    for d in (Path(vimex_jax.__file__).resolve().parent.parent / "benchmarks", Path.cwd() / "benchmarks"):
        if d.is_dir():
            return d
    raise FileFormatError(
        "no benchmarks/ folder found: it ships with the source checkout, not the installed package; "
        f"run from the repository or set {ENV}=/path/to/vimex_jax/benchmarks")


def available(directory: Path) -> dict[str, str]:
    """{name: first line of the script's docstring} of the scripts (files not starting with _)."""
    out = {}
    for f in sorted(directory.glob("*.py")):
        if f.name.startswith("_"):
            continue
        try:
            doc = ast.get_docstring(ast.parse(f.read_text())) or ""
        except (SyntaxError, UnicodeDecodeError, OSError):
            doc = ""
        out[f.stem] = doc.strip().splitlines()[0] if doc.strip() else ""
    return out


def run(args) -> int:
    from vimex_jax.errors import InputError

    directory = benchmarks_dir()
    names = available(directory)
    if args.list or not args.name:
        if not args.list:
            print("usage: vimex bench NAME [ARGS...]; the benchmarks are:", file=sys.stderr)
        width = max((len(n) for n in names), default=0)
        for n, doc in names.items():
            print(f"  {n:{width}s}  {doc}")
        return 0 if args.list else 2
    if args.name not in names:
        raise InputError(f"no benchmark {args.name!r} in {directory}; available: {', '.join(names) or 'none'}")
    cmd = [sys.executable, str(directory / f"{args.name}.py"), *args.bench_args]
    env = dict(os.environ)
    root = str(directory.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return subprocess.call(cmd, cwd=root, env=env)
