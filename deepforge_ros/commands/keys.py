"""`deepforge keys`: Ed25519 key pairs, a controller's (commands) or a lab's (measurements).

See ``deepforge_ros.graph.auth`` and SECURITY.md.

    deepforge keys generate DIR [--name controller] [--force]   # DIR/NAME.key (0600), .pub
    deepforge keys show FILE                                     # key id of a key file

Give the private key file to the controller (``mpc_node -p signing_key:=DIR/controller.key``)
and only the public one to the press (``plant_node -p command_public_keys:=DIR/controller.pub``)
and to whoever checks a recorded run (``deepforge replay BAG --rerun --public-key ...``).
A lab's pair (``--name lab``): the private key to ``deepforge measure --key``, the public one to
the controller (``mpc_node -p measurement_public_keys:=DIR/lab.pub``).
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``deepforge keys`` to its parser."""
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    generate = sub.add_parser("generate", help="write a new key pair: NAME.key (mode 0600) and "
                              "NAME.pub")
    generate.add_argument("directory", help="where to write the files (created mode 0700)")
    generate.add_argument("--name", default="controller", help="file stem (default controller)")
    generate.add_argument("--force", action="store_true", help="replace existing files")
    show = sub.add_parser("show", help="the key id of a public or private key file")
    show.add_argument("file")
    for action in (generate, show):
        action.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    """Generate a key pair or show a key id; exit 2 on a key file error."""
    from deepforge_ros.graph import auth

    try:
        if args.action == "generate":
            private, public, key_id = auth.generate_key_pair(args.directory, args.name,
                                                             overwrite=args.force)
            result = {"key_id": key_id, "private_key": str(private), "public_key": str(public)}
            text = (f"key id {key_id}\n  private key {private} (mode 0600: the controller's "
                    f"signing_key)\n  public key  {public} (the press's command_public_keys)")
        else:
            key = (auth.load_private_key(args.file).public_key()
                   if _is_private(args.file) else auth.load_public_key(args.file))
            result = {"key_id": auth.key_id_of(key), "file": args.file}
            text = f"{args.file}: key id {result['key_id']}"
    except auth.KeyFileError as error:
        print(f"deepforge keys: {error}", file=sys.stderr)
        return 2
    print(json.dumps(result) if args.json else text)
    return 0


def _is_private(path: str) -> bool:
    try:
        with open(path, "rb") as file:
            return b"PRIVATE KEY" in file.read(64)
    except OSError:
        return False
