"""``rthm certs``: a lab CA and one certificate per identity of a deployment
(:func:`rthm.transport.security.make_certs`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from rthm.launcher.deployment import load_deployment
from rthm.transport.security import ROLES, make_certs


def cmd_certs(args: Any) -> int:
    names = list(args.name)
    roles: list[str] = list(ROLES)
    if args.deployment:
        dep = load_deployment(Path(args.deployment))
        roles = [*dict.fromkeys([*dep.processes(), "launcher", "router"])]
        host = urlsplit("//" + dep.hub.split("/", 1)[-1]).hostname
        if host and host not in ("0.0.0.0", "::"):
            names.append(host)
    folder = Path(args.folder)
    written = make_certs(folder, names=names, days=args.days, roles=roles, replace=args.new_ca)
    print(f"rthm certs: {len(written)} files in {folder} (keys readable by their owner only)")
    print(f"  lab CA      {folder / 'ca.pem'} (its key ca.key: keep it on this host only)")
    for role in roles:
        print(f"  {role:<11} {folder / (role + '.pem')}, {folder / (role + '.key')}")
    print("  router certificate valid for: " + ", ".join(dict.fromkeys(
        ["127.0.0.1", "localhost", *names])))
    print("Copy to another host only ca.pem and the .pem/.key of the processes it runs (and "
          "launcher.*); point the deployment's [security] certs at the folder.")
    return 0


def add_parser(sub: Any) -> None:
    sp = sub.add_parser("certs", help="make a lab CA and per-role certificates (mutual TLS)")
    sp.add_argument("folder", help="where to write them (created 0700)")
    sp.add_argument("--deployment", help="deployment file: one identity per process it runs, "
                    "and the hub's host in the router's certificate")
    sp.add_argument("--name", action="append", default=[],
                    help="another DNS name or IP address the router is reached at (repeatable)")
    sp.add_argument("--days", type=int, default=365, help="validity [days] (default 365)")
    sp.add_argument("--new-ca", action="store_true",
                    help="make a new CA even if the folder has one (every host needs the new "
                    "ca.pem then)")
    sp.set_defaults(func=cmd_certs)
