"""The URLs a tool prints: a wildcard bind (0.0.0.0, ::) prints the machine's host name and its
non-loopback addresses, never the wildcard; a specific host is printed as given, IPv6 bracketed."""

import ipaddress
import socket
from urllib.parse import urlsplit

from every9d.tools.server import local_addresses, shareable_urls, tool_url


def _is_this_machine(address: str) -> bool:
    """Independent of the code under test: only an address of this machine can be bound."""
    family = socket.AF_INET6 if ":" in address else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((address, 0))
        except OSError:
            return False
    return True


def test_a_wildcard_host_prints_the_host_name_and_the_machines_addresses():
    urls = shareable_urls("0.0.0.0", 8470, "tok-12345678")
    assert urls[0] == f"http://{socket.gethostname()}:8470/?token=tok-12345678"
    assert not any("0.0.0.0" in u for u in urls)
    hosts = [urlsplit(u).hostname for u in urls[1:]]
    assert len(set(hosts)) == len(hosts)
    for h in hosts:
        ip = ipaddress.ip_address(h)
        assert ip.version == 4 and not ip.is_loopback and _is_this_machine(h), h
    assert all(u.endswith(":8470/?token=tok-12345678") for u in urls)
    # the tool's own `url` is the first of them
    assert tool_url("0.0.0.0", 8470, "tok-12345678") == urls[0]
    assert shareable_urls("", 8470, None) == [u.split("?")[0] for u in urls]


def test_an_ipv6_wildcard_takes_both_families_bracketed():
    urls = shareable_urls("::", 9000, None)
    assert urls[0] == f"http://{socket.gethostname()}:9000/"
    assert not any("[::]" in u for u in urls)
    v4 = set(local_addresses(ipv6=False))
    for u in urls[1:]:
        host = urlsplit(u).netloc.rsplit(":", 1)[0]
        if ":" in host:  # IPv6: bracketed, global (a link-local address needs a zone a URL cannot carry)
            assert host.startswith("[") and host.endswith("]")
            ip = ipaddress.ip_address(host[1:-1])
            assert not ip.is_loopback and not ip.is_link_local and _is_this_machine(str(ip)), u
        else:
            assert host in v4
    assert v4 <= {urlsplit(u).hostname for u in urls}  # dual stack: the IPv4 addresses as well


def test_a_specific_host_is_kept():
    assert shareable_urls("127.0.0.1", 8471, None) == ["http://127.0.0.1:8471/"]
    assert shareable_urls("192.0.2.7", 8471, "abcdefgh") == ["http://192.0.2.7:8471/?token=abcdefgh"]
    assert shareable_urls("lab-pc.example", 8471, None) == ["http://lab-pc.example:8471/"]
    assert shareable_urls("fd00::2", 80, None) == ["http://[fd00::2]:80/"]
    assert shareable_urls("[::1]", 80, None) == ["http://[::1]:80/"]
    assert tool_url("::1", 8470, "tok-12345678") == "http://[::1]:8470/?token=tok-12345678"
