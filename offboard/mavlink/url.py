"""MAVLink connection URLs, spelled as MAVSDK spells them.

    udpin://HOST:PORT          listen on HOST:PORT; reply to the last sender (PX4 SITL sends to 14540+i)
    udpout://HOST:PORT         send to HOST:PORT from an ephemeral local port
    udpout://HOST:PORT?bind=LOCALPORT   ... from a given local port (also "udpout://HOST:PORT@LOCALPORT")
    serial:///dev/ttyUSB0:921600        a serial device at a baud rate (":BAUD" optional, default 57600)

``udp://:14540`` (MAVSDK's legacy spelling of ``udpin://0.0.0.0:14540``) is accepted too.
"""

from __future__ import annotations

from dataclasses import dataclass

SCHEMES = ("udpin", "udpout", "serial")
DEFAULT_BAUD = 57600
BAUD_RATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600,
              1000000, 1152000, 1500000, 2000000, 3000000)


@dataclass(frozen=True)
class Endpoint:
    """A parsed URL. ``host``/``port`` are the listen address (udpin) or the remote (udpout)."""

    scheme: str  # "udpin" | "udpout" | "serial"
    host: str = ""
    port: int = 0
    local_port: int = 0  # udpout only; 0 = ephemeral
    device: str = ""  # serial only
    baud: int = 0  # serial only

    def __str__(self) -> str:
        if self.scheme == "serial":
            return f"serial://{self.device}:{self.baud}"
        tail = f"?bind={self.local_port}" if self.local_port else ""
        return f"{self.scheme}://{self.host}:{self.port}{tail}"


def _port(text: str, url: str, what: str = "port") -> int:
    if not text.isdigit():
        raise ValueError(f"MAVLink URL {url!r}: {what} {text!r} is not a number")
    p = int(text)
    if not 0 <= p <= 65535:
        raise ValueError(f"MAVLink URL {url!r}: {what} {p} is outside 0..65535")
    return p


def _host_port(rest: str, url: str) -> tuple[str, int]:
    if ":" not in rest:
        raise ValueError(f"MAVLink URL {url!r}: missing ':PORT' after the host")
    host, port = rest.rsplit(":", 1)
    if host.startswith("[") and host.endswith("]"):  # [::1]:14540
        host = host[1:-1]
    return host, _port(port, url)


def parse_url(s: str) -> Endpoint:
    """Parse a MAVSDK-style connection URL; raises ValueError naming the bad part."""
    url = s
    if not isinstance(s, str) or "://" not in s:
        raise ValueError(f"MAVLink URL {s!r}: expected SCHEME://..., schemes: {', '.join(SCHEMES)}")
    scheme, rest = s.split("://", 1)
    scheme = scheme.lower()
    if scheme == "udp":  # legacy MAVSDK spelling of udpin
        scheme = "udpin"
    if scheme not in SCHEMES:
        raise ValueError(f"MAVLink URL {url!r}: unknown scheme {scheme!r}, expected one of {', '.join(SCHEMES)}")

    if scheme == "serial":
        if not rest.startswith("/"):
            raise ValueError(f"MAVLink URL {url!r}: serial device must be an absolute path like /dev/ttyUSB0")
        device, baud = rest, DEFAULT_BAUD
        head, _, tail = rest.rpartition(":")
        if head:
            if not tail.isdigit():
                raise ValueError(f"MAVLink URL {url!r}: baud rate {tail!r} is not a number")
            device, baud = head, int(tail)
            if baud not in BAUD_RATES:
                raise ValueError(f"MAVLink URL {url!r}: baud rate {baud} is not a standard rate "
                                 f"({', '.join(map(str, BAUD_RATES))})")
        return Endpoint("serial", device=device, baud=baud)

    local_port = 0
    if "?" in rest:
        rest, query = rest.split("?", 1)
        key, _, val = query.partition("=")
        if key != "bind" or not val:
            raise ValueError(f"MAVLink URL {url!r}: unknown query {query!r}, only 'bind=LOCALPORT'")
        local_port = _port(val, url, "bind port")
    elif "@" in rest:
        rest, lp = rest.rsplit("@", 1)
        local_port = _port(lp, url, "local port")
    host, port = _host_port(rest, url)
    if scheme == "udpin":
        if local_port:
            raise ValueError(f"MAVLink URL {url!r}: a local port only makes sense for udpout")
        return Endpoint("udpin", host=host or "0.0.0.0", port=port)
    if not host or host in ("0.0.0.0", "::"):
        raise ValueError(f"MAVLink URL {url!r}: udpout needs a remote host, got {host or 'none'!r}")
    if port == 0:
        raise ValueError(f"MAVLink URL {url!r}: udpout needs a remote port, got 0")
    return Endpoint("udpout", host=host, port=port, local_port=local_port)
