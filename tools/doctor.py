"""harvestnet-doctor: is this topology's pipeline healthy? Says plainly what is missing.

Checks, in order: the topology validates; each Zenoh endpoint it names answers (TCP-based ones);
a router answers; every stage of the topology is on the bus with a fresh heartbeat.
"""

from __future__ import annotations

import argparse
import socket
import sys

from harvestnet import topology
from harvestnet.storage.database import server_endpoint
from harvestnet.tools.client import Stopper, ToolError, bus_of_topology, live_stages, open_client
from harvestnet.tools.console import add_version

TCP_BASED = ("tcp", "tls", "ws")  # endpoints a plain TCP connect can probe


def probe(endpoint: str, timeout_s: float = 2.0) -> str | None:
    """None if the endpoint accepts a TCP connection, else why not (or that it cannot be probed)."""
    proto, _, address = endpoint.partition("/")
    address = address.split("#")[0]  # Zenoh endpoint options come after '#'
    host, _, port = address.rpartition(":")
    if proto not in TCP_BASED:
        return f"not checked ({proto} endpoints cannot be probed with TCP)"
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return None
    except (OSError, ValueError) as exc:
        return getattr(exc, "strerror", None) or str(exc)


def endpoints(topo: topology.Topology) -> list[tuple[str, str]]:
    """(what, endpoint) for everything the topology says to connect to."""
    z = topo.model.zenoh
    out = [("router", e) for e in z.router_endpoints]
    for name, host in topo.model.hosts.items():
        out += [(f"host {name}'s router", e) for e in host.router]
        out += [(f"host {name} connects to", e) for e in host.connect]
    if database := server_endpoint(topo.cloud_database):
        out.append(("cloud database", database))
    return out


def launch_command(topo: topology.Topology) -> str:
    """The command that starts this topology as the doctor was given it, overrides included."""
    return " ".join(["harvestnet-launch", topo.path.name, *(f"--set {s}" for s in topo.overrides)])


def diagnose(topo: topology.Topology, wait_s: float) -> list[str]:
    """Problems found, one plain sentence each; empty when all is well."""
    problems = []
    for what, ep in endpoints(topo):
        why = probe(ep)
        if why is None:
            print(f"ok    {what} {ep} accepts connections")
        elif why.startswith("not checked"):
            print(f"skip  {what} {ep}: {why}")
        else:
            hint = {
                "router": f"is the pipeline running? start it with `{launch_command(topo)}`",
                "cloud database": "is the PostgreSQL server up, and listening there (listen_addresses)?",
            }.get(
                what, "is the machine it names up, and listening there?"
            )  # a host's own extra link
            problems.append(f"{what} {ep} does not answer ({why}): {hint}")
    bus = bus_of_topology(topo)
    try:
        session = open_client(bus, wait_s)
    except ToolError as exc:
        return problems + [str(exc)]
    print(f"ok    reached {bus.describe()}")
    try:
        rows = {r["stage"]: r for r in live_stages(session, bus, wait_s, Stopper())}
    finally:
        session.close()
    for st in topo.stages.values():
        row = rows.pop(st.name, None)
        start = f"`{launch_command(topo)} --host {st.host}`"
        if row is None:
            problems.append(
                f"stage {st.name} ({st.kind}, host {st.host}) is not on the bus: start it with {start}"
            )
        elif row["disk_low"]:
            problems.append(f"stage {st.name} ({st.kind}, host {st.host}): {row['disk_low']}")
        elif row["status"] != "ok":
            problems.append(
                f"stage {st.name} ({st.kind}, host {st.host}) is {row['status']}: its last heartbeat is "
                f"{row['heartbeat_age_s']} s old (hung, or its host lost the link)"
            )
        else:
            print(f"ok    stage {st.name} ({st.kind}) on {st.host}: {row['state']}")
    for name, row in rows.items():
        print(
            f"note  stage {name} on {row['host']} is on the bus but not in the topology (attached?)"
        )
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="harvestnet-doctor", description=__doc__)
    add_version(ap)
    ap.add_argument("topology", nargs="?", default="topology.yaml")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a topology value"
    )
    ap.add_argument(
        "--wait",
        type=float,
        default=3.0,
        metavar="S",
        help="how long to wait for answers (default 3)",
    )
    args = ap.parse_args(argv)
    try:
        topo = topology.load(args.topology, args.set)
    except topology.TopologyError as exc:
        print(f"FAIL  topology: {exc}")
        return 2
    print(f"ok    {args.topology}: {len(topo.stages)} stages on {len(topo.model.hosts)} host(s)")
    problems = diagnose(topo, args.wait)
    for p in problems:
        print(f"FAIL  {p}")
    print("all good" if not problems else f"{len(problems)} problem(s)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
