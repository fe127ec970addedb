"""Where a webhook may post: public addresses, and private ones an operator allowed.

A webhook URL is the API server making a request on a team's behalf, from inside the
installation's network: without a guard a team could make it POST to the metadata service
(169.254.169.254), the database's admin port or anything on loopback (server-side request
forgery). So a URL whose host resolves to an address that is not globally routable
(loopback, private, link-local, shared, reserved, multicast, unspecified; IPv4-mapped IPv6
included) is refused, unless the operator's allow-list (``PIRQA_WEBHOOK_ALLOW_HOSTS``: host
names, addresses or networks in CIDR form, comma-separated) names its host or covers the
address.

The check runs at registration (a 422) and again at every delivery, on a fresh resolution,
and the delivery then connects to exactly the address that was checked (the Host header and
the TLS server name stay the URL's host): a name that resolved to a public address at
registration and to a private one later (DNS rebinding) is refused at that try, which the
outbox records as failed.
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from urllib.parse import urlsplit, urlunsplit

Address = ipaddress.IPv4Address | ipaddress.IPv6Address
Network = ipaddress.IPv4Network | ipaddress.IPv6Network
Resolver = Callable[[str, int], list[str]]


class TargetRefused(ValueError):
    """A webhook URL the API must not post to; the message says why and what to do."""


@dataclass(frozen=True)
class AllowList:
    """The operator's exceptions: host names (exact, case-insensitive) and networks."""

    hosts: frozenset[str]
    networks: tuple[Network, ...]

    @classmethod
    def parse(cls, entries: Iterable[str]) -> AllowList:
        """``entries``: host names, IP addresses or CIDR networks. Raises ValueError on a
        malformed network."""
        hosts, networks = set(), []
        for raw in entries:
            entry = raw.strip().lower().strip("[]")
            if not entry:
                continue
            try:
                networks.append(ipaddress.ip_network(entry, strict=False))
            except ValueError:
                if "/" in entry:
                    raise ValueError(f"{raw!r} is not a network in CIDR form") from None
                hosts.add(entry.rstrip("."))
        return cls(hosts=frozenset(hosts), networks=tuple(networks))

    def allows(self, host: str, address: Address) -> bool:
        return host.lower().rstrip(".") in self.hosts or any(
            address.version == n.version and address in n for n in self.networks)


@dataclass(frozen=True)
class Target:
    """A checked URL: the address to connect to, and what the request must say instead."""

    url: str  # the URL with the checked address in place of the host name
    host_header: str
    sni_hostname: str | None  # https: the name the certificate must be valid for


def system_resolver(host: str, port: int) -> list[str]:
    """Every address ``host`` resolves to (A and AAAA), as the system resolver answers."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    return list(dict.fromkeys(info[4][0] for info in infos))


def _unmapped(address: Address) -> Address:
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return address.ipv4_mapped
    return address


def _kind(address: Address) -> str:
    for name in ("unspecified", "loopback", "link_local", "private", "multicast", "reserved"):
        if getattr(address, f"is_{name}"):
            return name.replace("_", "-")
    return "not globally routable"


def check(url: str, allow: AllowList, *, resolve: Resolver = system_resolver) -> Target:
    """Resolve ``url``'s host and check every address; return where to connect.

    Raises :class:`TargetRefused` when the host does not resolve, or resolves to an address
    that is not public and that the allow-list does not cover.
    """
    parts = urlsplit(url)
    host = parts.hostname or ""
    if parts.scheme not in ("http", "https") or not host:
        raise TargetRefused("the webhook URL must be an http:// or https:// URL with a host")
    port = parts.port or (443 if parts.scheme == "https" else 80)
    try:
        literal: Address | None = ipaddress.ip_address(host)
    except ValueError:
        literal = None
    if literal is not None:
        found = [str(literal)]
    else:
        try:
            found = resolve(host, port)
        except (OSError, UnicodeError) as exc:
            raise TargetRefused(f"the webhook host {host!r} does not resolve ({exc}); use a "
                                "name the API server can look up") from None
        if not found:
            raise TargetRefused(f"the webhook host {host!r} resolves to no address")
    addresses = [_unmapped(ipaddress.ip_address(a.split("%", 1)[0])) for a in found]
    for address in addresses:
        public = address.is_global and not (address.is_multicast or address.is_reserved)
        if not public and not allow.allows(host, address):
            kind = _kind(address)
            what = f"{'an' if kind[0] in 'aeiou' else 'a'} {kind} address"
            seen = (f"{host!r} resolves to {address}, {what}" if literal is None
                    else f"{address} is {what}")
            raise TargetRefused(
                f"webhooks may not post to private networks: {seen}; use a public URL, or "
                "ask an operator to allow this host (PIRQA_WEBHOOK_ALLOW_HOSTS)")
    chosen = addresses[0]
    netloc = f"[{chosen}]" if chosen.version == 6 else str(chosen)
    if parts.port is not None:
        netloc += f":{parts.port}"
    host_header = host if parts.port is None else f"{host}:{parts.port}"
    if ":" in host and parts.port is None:  # an IPv6 literal host
        host_header = f"[{host}]"
    elif ":" in host:
        host_header = f"[{host}]:{parts.port}"
    pinned = urlunsplit((parts.scheme, netloc, parts.path or "/", parts.query, ""))
    return Target(url=pinned, host_header=host_header,
                  sni_hostname=host if parts.scheme == "https" and literal is None else None)
