"""`follower mavlink ...`: MAVLink 2 signing for a MAVLink vehicle (docs/vehicles.md, "Signing").

    follower mavlink keygen FILE                      write a new random signing key (mode 0600)
    follower mavlink setup-signing --config FILE      install the config's link.signing_key on the vehicle

setup-signing sends SETUP_SIGNING over the configured link (the daemon must not be running: it holds
the link) and waits until the vehicle answers with a frame signed with the key; exit 0 then, else one
line on stderr and exit 1.
"""

from __future__ import annotations

import asyncio
import sys

from follower.commands.args import TIMEOUT, InputFile, OutputFile


def register(sub) -> None:
    p = sub.add_parser("mavlink", help="MAVLink signing: write a key, install it on the vehicle",
                       description=__doc__.split("\n\n")[0])
    msub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    keygen = msub.add_parser("keygen", help="write a new random signing key to FILE (mode 0600)")
    keygen.add_argument("file", type=OutputFile())
    keygen.add_argument("--force", action="store_true", help="replace FILE if it exists")
    keygen.set_defaults(handler=_keygen)
    setup = msub.add_parser("setup-signing", help="install the config's link.signing_key on the vehicle")
    setup.add_argument("--config", metavar="FILE", type=InputFile(), required=True,
                       help="daemon config: its [link] (kind mavlink) names the vehicle, address and key")
    setup.add_argument("--timeout", type=TIMEOUT, default=10.0, help="how long to wait for the vehicle, s")
    setup.set_defaults(handler=_setup_signing)


def _keygen(args) -> int:
    from pathlib import Path

    from follower.links.mavlink.signing import write_key_file

    path = Path(args.file)
    if args.force and path.exists():
        path.unlink()
    write_key_file(path)
    print(f"{path}: new MAVLink signing key (mode 0600); set link.signing_key = \"{path}\" and run "
          "`follower mavlink setup-signing --config FILE`")
    return 0


def _setup_signing(args) -> int:
    from follower.config import ConfigError, load_config
    from follower.links.mavlink.signing import install_key, read_key_file

    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    link = config.link
    if link.kind != "mavlink" or link.signing_key is None:
        print(f"error: {args.config}: setup-signing needs [link] kind = \"mavlink\" with link.signing_key set",
              file=sys.stderr)
        return 2
    ok, sentence = asyncio.run(install_key(link, read_key_file(link.signing_key), timeout=args.timeout))
    print(sentence, file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1
