import pytest

from offboard.mavlink.url import Endpoint, parse_url


@pytest.mark.parametrize("url, want", [
    ("udpin://0.0.0.0:14540", Endpoint("udpin", host="0.0.0.0", port=14540)),
    ("udpin://:14541", Endpoint("udpin", host="0.0.0.0", port=14541)),
    ("udp://:14540", Endpoint("udpin", host="0.0.0.0", port=14540)),
    ("udpout://127.0.0.1:14580", Endpoint("udpout", host="127.0.0.1", port=14580)),
    ("udpout://127.0.0.1:14580?bind=14540", Endpoint("udpout", host="127.0.0.1", port=14580, local_port=14540)),
    ("udpout://10.0.0.2:14580@14541", Endpoint("udpout", host="10.0.0.2", port=14580, local_port=14541)),
    ("udpout://[::1]:14580", Endpoint("udpout", host="::1", port=14580)),
    ("serial:///dev/ttyUSB0:921600", Endpoint("serial", device="/dev/ttyUSB0", baud=921600)),
    ("serial:///dev/ttyACM0", Endpoint("serial", device="/dev/ttyACM0", baud=57600)),
])
def test_parse(url, want):
    assert parse_url(url) == want


@pytest.mark.parametrize("url, words", [
    ("14540", "SCHEME://"),
    ("tcp://127.0.0.1:5760", "unknown scheme 'tcp'"),
    ("udpin://0.0.0.0", "missing ':PORT'"),
    ("udpin://0.0.0.0:abc", "port 'abc' is not a number"),
    ("udpout://127.0.0.1:70000", "port 70000 is outside"),
    ("udpout://:14580", "udpout needs a remote host"),
    ("udpout://127.0.0.1:0", "needs a remote port"),
    ("udpout://127.0.0.1:14580?port=3", "unknown query 'port=3'"),
    ("udpin://0.0.0.0:14540@5", "local port only makes sense for udpout"),
    ("serial://dev/ttyUSB0:57600", "absolute path"),
    ("serial:///dev/ttyUSB0:fast", "baud rate 'fast'"),
    ("serial:///dev/ttyUSB0:12345", "baud rate 12345 is not a standard rate"),
])
def test_errors_name_the_bad_part(url, words):
    with pytest.raises(ValueError, match=None) as e:
        parse_url(url)
    assert words in str(e.value) and repr(url) in str(e.value)


def test_str_round_trip():
    for url in ("udpin://0.0.0.0:14540", "udpout://127.0.0.1:14580?bind=14541", "serial:///dev/ttyS1:115200"):
        assert parse_url(str(parse_url(url))) == parse_url(url)
