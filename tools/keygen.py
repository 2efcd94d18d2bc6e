"""`odomlearn keygen -o DIR`: an Ed25519 key pair for signing weight snapshots.

DIR/trainer.key (private, PKCS#8 PEM, mode 0600) goes to the trainer (--signing-key, env
ODOMLEARN_SIGNING_KEY); DIR/trainer.pub to every inference service (--trusted-keys, env
ODOMLEARN_TRUSTED_KEYS). `odomlearn up` and `odomlearn demo` make one per run directory themselves.
"""

from __future__ import annotations

import sys

from odomlearn.common.runtime import cli
from odomlearn.common.wire import signing


def build_parser():
    p = cli.tool_parser("odomlearn keygen", "Make an Ed25519 key pair that signs weight snapshots.")
    p.add_argument("-o", "--output", default=".", metavar="DIR", help="directory for NAME.key and NAME.pub")
    p.add_argument("--name", default="trainer", help="file name stem")
    p.add_argument("--force", action="store_true", help="replace an existing pair")
    return p


def main(argv: list[str] | None = None) -> int:
    args = cli.parse_args(build_parser(), argv)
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
