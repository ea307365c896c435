"""The ``vimex`` command: one entry point, one module per subcommand.

Each module in this package defines ``register(subparsers)``, which adds its parser and sets
``func`` to a function of the parsed arguments returning an exit code. Modules import JAX and
the heavy parts inside ``func`` so ``vimex --help`` answers at once.

User mistakes raise :class:`vimex_jax.errors.VimexError`; they end with one line on stderr and
exit code 2, never a traceback. ``VIMEX_DEBUG=1`` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys

# Order of appearance in ``vimex --help``.
SUBCOMMANDS = (
    "demo",
    "infer",
    "featurize",
    "describe",
    "annotate",
    "negatives",
    "weights",
    "eval",
    "bench",
)

DESCRIPTION = """\
Describe a vision task to a robot with a few photos and scribbles, then turn RGB-D scenes into
recognised objects, 3D part fields and 6-DoF grasps.

Start with `vimex demo` (no weights, no downloads). Every subcommand has its own --help.
"""


def add_featurizer_options(p: argparse.ArgumentParser, default: str | None = "classical", grid: bool = True) -> None:
    """``--featurizer`` and ``--weights`` (and ``--stride``, ``--image-size``) for every command
    that featurizes, spelled and defaulted the same way; ``default=None`` means "the store's own"."""
    p.add_argument(
        "--featurizer",
        default=default,
        metavar="NAME",
        help="'classical' (weight-free) or a DINOv2 variant such as dinov2_vitb14"
        + (" (default: %(default)s)" if default else " (default: the store's own)"),
    )
    p.add_argument("--weights", metavar="DIR",
                   help="converted DINOv2 weights (directory, or a raw .pth/.safetensors; default: the cache)")
    if grid:
        p.add_argument("--stride", type=int, default=14, help="patch stride in crop pixels (default: %(default)s)")
        p.add_argument("--image-size", type=int, default=224, help="crop side in pixels (default: %(default)s)")


class _Deprecated(argparse.Action):
    """An old spelling of an option: stores into the new option's ``dest`` and says so on stderr."""

    def __init__(self, option_strings, dest, new: str, **kwargs):
        self.new = new
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"vimex: {option_string} is deprecated; use {self.new}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_deprecated_alias(p: argparse.ArgumentParser, old: str, new: str, dest: str) -> None:
    """Accept ``old`` as a deprecated spelling of ``new`` (same ``dest``), hidden from --help."""
    p.add_argument(old, dest=dest, action=_Deprecated, new=new, metavar="NAME", help=argparse.SUPPRESS)


#: ``grasp.gripper.GRIPPERS``' names, spelled here so that building the parser does not import JAX.
GRIPPER_NAMES = ("default", "robotiq_2f85", "franka_hand")


def add_gripper_option(p: argparse.ArgumentParser) -> None:
    """``--gripper NAME|file.json``: the gripper the grasps are planned for (and judged with)."""
    p.add_argument("--gripper", default="default", metavar="NAME|JSON",
                   help=f"gripper preset ({', '.join(GRIPPER_NAMES)}) or a JSON file of GripperConfig fields "
                        "(default: default, an 8 cm parallel gripper)")


def gripper_from(args):
    """The :class:`~vimex_jax.grasp.gripper.GripperConfig` ``--gripper`` names (InputError if unknown)."""
    from vimex_jax.errors import InputError
    from vimex_jax.grasp.gripper import load_gripper

    try:
        return load_gripper(args.gripper)
    except InputError as err:
        raise InputError(f"--gripper: {err}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vimex",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="compile everything anew instead of reusing the on-disk XLA cache "
                             "(also: VIMEX_COMPILE_CACHE=off; default folder ~/.cache/vimex_jax/xla)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        modname = f"{__name__}.{name}_cmd"
        if importlib.util.find_spec(modname) is None:
            continue
        importlib.import_module(modname).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from vimex_jax.errors import VimexError

    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0 if args.command is None else 2
    if not args.no_compile_cache:
        from vimex_jax import compile_cache

        compile_cache.enable()
    try:
        return int(args.func(args) or 0)
    except VimexError as err:
        if os.environ.get("VIMEX_DEBUG"):
            raise
        print(f"vimex {args.command}: error: {err}", file=sys.stderr)
        return 2
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as err:
        if os.environ.get("VIMEX_DEBUG"):
            raise
        print(f"vimex {args.command}: error: {err.strerror}: {err.filename}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vimex {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
