"""Ambiguous framing (RFC 9112 6.1): Content-Length with Transfer-Encoding is refused and the
connection closed, by the real server (uvicorn + h11), so no request can be smuggled behind it."""

import socket

from viik.server_process import ServerProcess


def _exchange(port: int, raw: bytes) -> tuple[bytes, bool]:
    """(everything the server sent, whether it closed the connection) for one raw request."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(raw)
        data, closed = b"", False
        sock.settimeout(3)
        try:
            while True:
                chunk = sock.recv(65536)
                if not chunk:
                    closed = True
                    break
                data += chunk
        except TimeoutError:
            pass
    return data, closed


def test_content_length_with_chunked_is_a_400_and_the_connection_closes():
    body = b'{"poses": []}'
    chunked = b"%x\r\n%s\r\n0\r\n\r\n" % (len(body), body)
    smuggled = b"GET /v1/healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
    raw = (b"POST /v1/solve HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
           b"Content-Length: %d\r\nTransfer-Encoding: chunked\r\n\r\n" % len(chunked)) + chunked + smuggled
    with ServerProcess(env={"VIIK_LOG_REQUESTS": "false"}) as server:
        data, closed = _exchange(server.port, raw)
        plain, _ = _exchange(server.port, b"GET /v1/healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
    assert data.startswith(b"HTTP/1.1 400") and b"ambiguous_framing" in data, data[:300]
    assert closed and data.count(b"HTTP/1.1") == 1, data       # the smuggled request was never answered
    assert plain.startswith(b"HTTP/1.1 200")
