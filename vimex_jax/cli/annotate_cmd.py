"""``vimex annotate``: the describing tool in the browser (paper section 4, Figure 1)."""

from __future__ import annotations

import argparse
import sys

HELP = "scribble parts, review mined negatives and check heatmaps in a local web page"

DESCRIPTION = """\
Start a local web app to describe a task by hand, then open the printed address in a browser
(nothing is opened for you). In the page you

  * scribble each named part over the exemplar photos (brush size, erase, undo; parts can be
    added, renamed and deleted). Strokes are saved as you lift the mouse, as the mask files
    SCRIBBLES/<object>/<part>/<image_stem>.png that `vimex describe --scribbles` reads, and
    every part in the task is rebuilt from them at once;
  * review the negatives that mining marks (nearer to the positives than the positives' median
    distance): keep, move to positives or remove; each choice is saved into the task at once;
  * check a part-probability heatmap of an exemplar or a scene photo (--scenes) for the current
    scribbles, to see whether they are enough.

Closing the browser loses nothing; reopening shows the saved state.

TASK_OR_IMAGES_DIR is either a task description (from `vimex describe`) or a folder of photos
of one object. For a folder PHOTOS the task is created on the fly (one object named after the
folder, classical featurizer unless --featurizer) in PHOTOS/task or --task, scribbles go to
PHOTOS/scribbles; running the same command again reopens it. For a task, the photos are looked
up in --images (default: the task's parent folder; IMAGES/<object>/ is tried first) and the
scribbles default to TASK/../scribbles.

The printed address carries a token that is new every run (http://127.0.0.1:PORT/?token=...):
open that address, not a bare http://127.0.0.1:PORT/. The first load stores the token as a
cookie of that browser and drops it from the address bar; a reload or a new tab on the same
address keeps working while the server runs. Requests without the token, with a Host other
than this server's (127.0.0.1, localhost, [::1] or --host, at --port) or, for edits, from
another site's page are refused with 403, so web pages in the same browser cannot read or
change the task. Scripts send the token as the X-Vimex-Token header.

The server binds 127.0.0.1 (this machine only) unless --host says otherwise; --host 0.0.0.0
serves every network this machine is on (a warning says so) and still needs the token, which
travels unencrypted over plain HTTP: use it only on a network you trust.

examples:
  vimex annotate photos/cup                      # creates photos/cup/task, prints the address
  vimex annotate photos/cup --negatives negs.store --scenes scenes/
  vimex annotate cup.task --images photos --masks masks/cup --port 9000
"""


def register(subparsers) -> None:
    p = subparsers.add_parser("annotate", help=HELP, description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", metavar="TASK_OR_IMAGES_DIR", help="a task description, or a folder of exemplar photos")
    p.add_argument("--port", type=int, default=8765, help="port to listen on (default: %(default)s; 0 = any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: %(default)s, this machine only; 0.0.0.0 = every network, with a warning)")
    p.add_argument("--task", metavar="DIR", help="where to create the task for a photo folder (default: IMAGES_DIR/task)")
    p.add_argument("--images", metavar="DIR", help="exemplar photos of a task (default: the task's parent folder)")
    p.add_argument("--masks", metavar="DIR", help="object masks, same file stems as the photos (default: whole image)")
    p.add_argument("--scribbles", metavar="DIR", help="scribble folder (default: beside the task, .../scribbles)")
    p.add_argument("--scenes", metavar="DIR", help="scene photos to try in the check view")
    p.add_argument("--negatives", metavar="STORE", help="negative store to attach when creating a task from photos")
    p.add_argument("--negative-images", metavar="DIR",
                   help="folder the store's relative source paths refer to (for thumbnails; default: the folder it was built from)")
    p.add_argument("--featurizer", default="classical", help="featurizer for a new task: 'classical' (default) or a DINOv2 variant")
    p.add_argument("--weights", metavar="DIR", help="DINOv2 weights (from `vimex weights convert`)")
    p.add_argument("--verbose", action="store_true", help="log every request on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    from vimex_jax.annotate import make_server, open_workspace
    from vimex_jax.errors import InputError

    if not 0 <= args.port <= 65535:
        raise InputError(f"--port must lie in 0..65535, got {args.port}")
    ws = open_workspace(args.path, task=args.task, images=args.images, masks=args.masks, scribbles=args.scribbles,
                        scenes=args.scenes, negatives=args.negatives, negative_images=args.negative_images,
                        featurizer=args.featurizer, weights=args.weights)
    server = make_server(ws, args.host, args.port, verbose=args.verbose)
    print(f"vimex annotate: task {ws.task_path}, scribbles {ws.scribbles}", file=sys.stderr)
    if not _loopback(args.host):
        port = server.guard.port
        print(f"warning: --host {args.host} serves beyond this machine: anyone who can reach port {port} "
              "and learns the token can read and edit this task, and plain HTTP sends the token unencrypted; "
              f"Host names accepted: {', '.join(server.guard.allowed_hosts)}"
              f"{f' and any IP address at port {port}' if server.guard.wildcard else ''}", file=sys.stderr)
    print(f"serving on {server.url}  (Ctrl+C to stop)", flush=True)
    try:
        server.serve_forever()
    finally:
        server.server_close()
    return 0


def _loopback(host: str) -> bool:
    """Whether ``host`` (an address or name to bind) stays on this machine."""
    import ipaddress

    host = host.strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
