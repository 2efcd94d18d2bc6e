"""`odomlearn keygen -o DIR`: an Ed25519 key pair for signing weight snapshots; `--tls`: the
certificates of TLS and mutual-TLS links.

DIR/trainer.key (private, PKCS#8 PEM, mode 0600) goes to the trainer (--signing-key, env
ODOMLEARN_SIGNING_KEY); DIR/trainer.pub to every inference service (--trusted-keys, env
ODOMLEARN_TRUSTED_KEYS). `odomlearn up` and `odomlearn demo` make one per run directory themselves.

With --tls: a CA (ca.pem, ca.key), the router's certificate (server.pem, X.509 v3, subjectAltName
= the --host names, serverAuth), a client certificate (client.pem, clientAuth) and copies of the
shipped zenoh-{router,client}-{tls,mtls}.json5 that point at them, so that
`odomlearn up --router-config DIR/zenoh-router-mtls.json5 --config DIR/zenoh-client-mtls.json5` runs
as it is. The shipped configs read /etc/odomlearn/tls/: `keygen --tls -o /etc/odomlearn/tls` fills it.

`odomlearn keygen --stream -o DIR`: DIR/stream.key instead, the secret (mode 0600) that every sample
and odometry is authenticated with; the bridge, trainer, inference, metrics and recorder of one run
all take the same file (--stream-key, env ODOMLEARN_STREAM_KEY; common/wire/streamkey.py).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import sys
from pathlib import Path

from odomlearn import deploy
from odomlearn.common.runtime import cli
from odomlearn.common.wire import signing, streamkey

#: Where the shipped TLS configs expect the files.
SHIPPED_TLS_DIR = "/etc/odomlearn/tls/"
TLS_CONFIGS = ("zenoh-router-tls.json5", "zenoh-client-tls.json5", "zenoh-router-mtls.json5", "zenoh-client-mtls.json5")
DEFAULT_HOSTS = ("localhost", "127.0.0.1")  # what `odomlearn up` connects to (tls/localhost:PORT)


def build_parser():
    p = cli.tool_parser("odomlearn keygen", __doc__.splitlines()[0].split(": ", 1)[1])
    p.add_argument("-o", "--output", default=".", metavar="DIR", help="directory to write into (default: here)")
    p.add_argument("--name", default="trainer", help="file name stem of the signing pair")
    p.add_argument("--force", action="store_true", help="replace existing files")
    p.add_argument(
        "--stream",
        action="store_true",
        help=f"make DIR/{streamkey.KEY_FILE} instead: the secret every sample and odometry is authenticated with",
    )
    g = p.add_argument_group("TLS (--tls)")
    g.add_argument(
        "--tls",
        action="store_true",
        help="make a CA, the router's and a client's certificates and the Zenoh configs that use them "
        "(instead of the signing pair)",
    )
    g.add_argument(
        "--host",
        action="append",
        default=None,
        metavar="NAME|IP",
        help="a name clients reach the router by, for its certificate (repeatable; default: localhost and "
        "127.0.0.1; add the router machine's hostname or address for other machines)",
    )
    g.add_argument("--days", type=int, default=365, help="validity of the certificates (the CA's: ten times it)")
    return p


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _key_usage(*allowed: str):
    """An X.509 KeyUsage with only the named bits set."""
    from cryptography import x509

    names = (
        "digital_signature",
        "content_commitment",
        "key_encipherment",
        "data_encipherment",
        "key_agreement",
        "key_cert_sign",
        "crl_sign",
        "encipher_only",
        "decipher_only",
    )
    return x509.KeyUsage(**{n: n in allowed for n in names})


def _san(host: str):
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _write_private(path: Path, data: bytes, overwrite: bool) -> None:
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    with os.fdopen(os.open(path, flags, 0o600), "wb") as f:
        f.write(data)


def write_tls(directory: str | Path, hosts=DEFAULT_HOSTS, days: int = 365, overwrite: bool = False) -> dict[str, Path]:
    """Writes ca, server and client .pem/.key (keys 0600) and the four TLS configs into `directory`;
    returns the paths by name ("ca", "server", "client", and each config file name). An existing file
    is an error unless overwrite (FileExistsError, before anything is written)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    out = {n: d / f"{n}.pem" for n in ("ca", "server", "client")} | {c: d / c for c in TLS_CONFIGS}
    files = [*out.values(), *(d / f"{n}.key" for n in ("ca", "server", "client"))]
    if not overwrite and (taken := [f.name for f in files if f.exists()]):
        raise FileExistsError(f"{d} already has {', '.join(taken)}: --force replaces them")
    now = datetime.datetime.now(datetime.UTC)
    pem = serialization.Encoding.PEM

    def save(name: str, key, cert) -> None:
        private = key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
        _write_private(d / f"{name}.key", private, overwrite=True)
        (d / f"{name}.pem").write_bytes(cert.public_bytes(pem))

    ca_key = _key()
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "odomlearn CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=10 * days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage("digital_signature", "key_cert_sign", "crl_sign"), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    save("ca", ca_key, ca)

    def leaf(name: str, common_name: str, usage, sans) -> None:
        key = _key()
        b = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(True, False, False, False, False, False, False, False, False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        )
        if sans:
            b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        save(name, key, b.sign(ca_key, hashes.SHA256()))

    leaf("server", hosts[0], ExtendedKeyUsageOID.SERVER_AUTH, [_san(h) for h in hosts])
    leaf("client", "odomlearn client", ExtendedKeyUsageOID.CLIENT_AUTH, [])
    prefix = str(d.resolve()) + "/"
    for name in TLS_CONFIGS:
        text = Path(deploy.path(name)).read_text().replace(SHIPPED_TLS_DIR, prefix)
        out[name].write_text(text)
    return out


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
    if args.tls:
        hosts = tuple(args.host or DEFAULT_HOSTS)
        if args.days < 1:
            cli.fail("--days must be at least 1")
        try:
            out = write_tls(args.output, hosts, args.days, overwrite=args.force)
        except (FileExistsError, OSError) as exc:
            cli.fail(str(exc))
        d = args.output.rstrip("/") or "."
        print(f"CA      {out['ca']} ({d}/ca.key signs certificates: keep it off the robots)")
        print(
            f"server  {out['server']} for {', '.join(hosts)}: the router's; clients must connect to one of these names"
        )
        print(f"client  {out['client']}: every program's own, for mutual TLS")
        print(f"configs {', '.join(str(out[c]) for c in TLS_CONFIGS)}")
        print(f"run     odomlearn up --router-config {d}/zenoh-router-mtls.json5 --config {d}/zenoh-client-mtls.json5")
        return 0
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
