"""`odomlearn keygen -o DIR`: an Ed25519 key pair for signing weight snapshots.

DIR/trainer.key (private, PKCS#8 PEM, mode 0600) goes to the trainer (--signing-key, env
ODOMLEARN_SIGNING_KEY); DIR/trainer.pub to every inference service (--trusted-keys, env
ODOMLEARN_TRUSTED_KEYS). `odomlearn up` and `odomlearn demo` make one per run directory themselves.

`odomlearn keygen --stream -o DIR`: DIR/stream.key instead, the secret (mode 0600) that every sample
and odometry is authenticated with; the bridge, trainer, inference, metrics and recorder of one run
all take the same file (--stream-key, env ODOMLEARN_STREAM_KEY; common/wire/streamkey.py).
"""

from __future__ import annotations

import os
import sys

from odomlearn.common.runtime import cli
from odomlearn.common.wire import signing, streamkey


def build_parser():
    p = cli.tool_parser("odomlearn keygen", "Make an Ed25519 key pair that signs weight snapshots.")
    p.add_argument("-o", "--output", default=".", metavar="DIR", help="directory for NAME.key and NAME.pub")
    p.add_argument("--name", default="trainer", help="file name stem")
    p.add_argument("--force", action="store_true", help="replace an existing pair")
    p.add_argument(
        "--stream",
        action="store_true",
        help=f"make DIR/{streamkey.KEY_FILE} instead: the secret every sample and odometry is authenticated with",
    )
    return p


def stream_key(args) -> int:
    """--stream: one random stream key, for every program of one run."""
    try:
        path = streamkey.write_stream_key(os.path.join(args.output, streamkey.KEY_FILE), overwrite=args.force)
    except (FileExistsError, OSError) as exc:
        print(f"odomlearn keygen: error: {exc}", file=sys.stderr)
        return 2
    print(f"stream key {path} (mode 0600): give the same file to the bridge, trainer, inference, metrics and")
    print(f"recorder of this run: --stream-key {path} (or {streamkey.ENV_STREAM_KEY}={path})")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
    if args.stream:
        return stream_key(args)
    try:
        key, pub = signing.write_keypair(args.output, args.name, overwrite=args.force)
    except (FileExistsError, OSError) as exc:
        print(f"odomlearn keygen: error: {exc}", file=sys.stderr)
        return 2
    kid = signing.Signer.from_file(key).key_id
    print(f"private key {key} (keep it on the trainer's machine, mode 0600)")
    print(f"public key  {pub} (give it to every inference service: --trusted-keys {pub})")
    print(f"key id      {kid}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
