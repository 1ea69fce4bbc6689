#!/usr/bin/env python3
"""Write a zenohd router config (json5) for one swarm: TLS with mutual authentication and
access control that lets drone N publish only under swarm/<swarm>/agent/N/**.

Why generated: Zenoh's access control has no "the subject's own id" variable, so every drone
needs its own rule, subject (matched by its certificate's common name, CN=droneN) and policy.
This script writes them for a list of ids, so the router config and the swarm config
cannot drift apart. Standard library only; runs on the router host.

    gen_router_config.py --swarm demo --ids 1-5 > /etc/zenoh/router.json5
    zenohd -c /etc/zenoh/router.json5

What the generated config enforces (all at the router; drones run in client mode and reach
each other only through routers, so a drone cannot bypass it):
  * only TLS links, and only clients presenting a certificate signed by the swarm CA (mTLS);
  * default deny; drone N may put/delete and declare liveliness tokens and queryables only
    under swarm/<swarm>/agent/N/**, and subscribe/query anywhere under swarm/<swarm>/**;
  * the coordinator (CN=coordinator) may also publish under swarm/<swarm>/cmd/**;
  * viewers (CN=viewer, e.g. `swarmctl view`, a ground station) may only read;
  * other routers (--peer-router CN, for sites linked router to router) may do everything
    under swarm/<swarm>/** (each router polices its own clients);
  * anything under swarm/<swarm>/** may be delivered (egress) to any authenticated client.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

READ_INGRESS = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"]
WRITE_INGRESS = ["put", "delete", "liveliness_token", "declare_queryable", "reply"]
ALL_MESSAGES = sorted(set(READ_INGRESS + WRITE_INGRESS))


def parse_ids(text: str) -> list[int]:
    ids: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = (int(x) for x in part.split("-", 1))
            ids.update(range(lo, hi + 1))
        else:
            ids.add(int(part))
    if not ids or min(ids) < 1 or max(ids) > 255:
        raise argparse.ArgumentTypeError("ids must be in 1..255, e.g. 1-5 or 1,2,7")
    return sorted(ids)


def router_config(swarm: str, ids: list[int], *, listen: list[str], connect: list[str], tls_dir: str,
                  name: str, coordinator_cn: str, viewer_cn: str, peer_router_cns: list[str]) -> dict[str, Any]:
    if not swarm or any(c in swarm for c in "/*$?#"):
        raise ValueError(f"swarm name {swarm!r} must be a single key-expression chunk")
    base = f"swarm/{swarm}"
    rules: list[dict[str, Any]] = [
        {"id": "swarm-read", "permission": "allow", "flows": ["ingress"], "messages": READ_INGRESS,
         "key_exprs": [f"{base}/**"]},
        {"id": "swarm-deliver", "permission": "allow", "flows": ["egress"], "messages": ALL_MESSAGES,
         "key_exprs": [f"{base}/**"]},
        {"id": "cmd-write", "permission": "allow", "flows": ["ingress"], "messages": WRITE_INGRESS,
         "key_exprs": [f"{base}/cmd/**"]},
        {"id": "router-all", "permission": "allow", "flows": ["ingress", "egress"], "messages": ALL_MESSAGES,
         "key_exprs": [f"{base}/**"]},
    ]
    subjects: list[dict[str, Any]] = [
        {"id": "coordinator", "cert_common_names": [coordinator_cn]},
        {"id": "viewer", "cert_common_names": [viewer_cn]},
    ]
    policies: list[dict[str, Any]] = [
        {"id": "coordinator", "rules": ["swarm-read", "swarm-deliver", "cmd-write"], "subjects": ["coordinator"]},
        {"id": "viewer", "rules": ["swarm-read", "swarm-deliver"], "subjects": ["viewer"]},
    ]
    for i in ids:
        rules.append({"id": f"drone{i}-own", "permission": "allow", "flows": ["ingress"], "messages": WRITE_INGRESS,
                      "key_exprs": [f"{base}/agent/{i}/**"]})
        subjects.append({"id": f"drone{i}", "cert_common_names": [f"drone{i}"]})
        policies.append({"id": f"drone{i}", "rules": ["swarm-read", "swarm-deliver", f"drone{i}-own"],
                         "subjects": [f"drone{i}"]})
    if peer_router_cns:
        subjects.append({"id": "routers", "cert_common_names": list(peer_router_cns)})
        policies.append({"id": "routers", "rules": ["router-all"], "subjects": ["routers"]})
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": f"{tls_dir}/ca.pem",
                    "listen_private_key": f"{tls_dir}/{name}.key",
                    "listen_certificate": f"{tls_dir}/{name}.pem",
                    "enable_mtls": True,
                    "connect_private_key": f"{tls_dir}/{name}.key",
                    "connect_certificate": f"{tls_dir}/{name}.pem",
                    "verify_name_on_connect": True,
                    "close_link_on_expiration": True,
                },
            },
        },
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        },
    }


def render(cfg: dict[str, Any], argv: list[str]) -> str:
    head = (
        "// zenohd router config for swarm-agent, generated by deploy/zenoh/gen_router_config.py\n"
        f"// arguments: {' '.join(argv) or '(defaults)'}\n"
        "// mTLS (only certificates from the swarm CA), default-deny access control, drone N may publish\n"
        "// only under swarm/<swarm>/agent/N/**. Regenerate instead of editing by hand.\n"
    )
    return head + json.dumps(cfg, indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--swarm", default="demo", help="swarm name (swarm.name in swarm.yaml)")
    ap.add_argument("--ids", type=parse_ids, default=parse_ids("1-5"), help="drone ids, e.g. 1-5 or 1,2,7")
    ap.add_argument("--listen", action="append", default=None, help="endpoint (repeatable); default tls/[::]:7447")
    ap.add_argument("--connect", action="append", default=[], help="another site's router, e.g. tls/hq.example:7447")
    ap.add_argument("--tls-dir", default="/etc/zenoh/tls", help="holds ca.pem, NAME.pem, NAME.key")
    ap.add_argument("--name", default="router", help="this router's certificate name (NAME.pem/NAME.key)")
    ap.add_argument("--coordinator-cn", default="coordinator")
    ap.add_argument("--viewer-cn", default="viewer")
    ap.add_argument("--peer-router", action="append", default=[], help="CN of another router allowed to link")
    ap.add_argument("-o", "--output", default="-", help="file to write (default stdout)")
    a = ap.parse_args(args)
    cfg = router_config(a.swarm, a.ids, listen=a.listen or ["tls/[::]:7447"], connect=a.connect, tls_dir=a.tls_dir,
                        name=a.name, coordinator_cn=a.coordinator_cn, viewer_cn=a.viewer_cn,
                        peer_router_cns=a.peer_router)
    text = render(cfg, args if a.output == "-" else [x for x in args if x not in ("-o", "--output", a.output)])
    if a.output == "-":
        sys.stdout.write(text)
    else:
        with open(a.output, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
