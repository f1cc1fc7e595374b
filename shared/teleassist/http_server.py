"""Limits of the HTTP servers (model-training's REST API, the operator console's page), given to uvicorn in one place.

Header and keep-alive timeouts, header size and connection count; :func:`header_timeout_protocol` adds the header
timeout uvicorn lacks. Why, and the values, are in docs/security.md ("HTTP limits").
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Any

__all__ = ["HttpLimits", "header_timeout_protocol", "uvicorn_options"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class HttpLimits:
    """What an HTTP server accepts from its clients.

    Parameters
    ----------
    header_timeout_s : float, default=10.0
        A request's line and headers must arrive within this time, in s, of the connection's opening (or of the
        first byte of the request on a kept-alive connection).
    keep_alive_timeout_s : float, default=5.0
        An idle kept-alive connection is closed after this time, in s (uvicorn's ``timeout_keep_alive``).
    max_header_bytes : int, default=16384
        Largest request line plus headers, in bytes (h11's ``max_incomplete_event_size``); larger ones get 400.
    max_connections : int, default=512
        Open connections (websockets included) at most; requests beyond it get 503 (``limit_concurrency``).
    """

    header_timeout_s: float = 10.0
    keep_alive_timeout_s: float = 5.0
    max_header_bytes: int = 16 * 1024
    max_connections: int = 512

    def __post_init__(self) -> None:
        for name in ("header_timeout_s", "keep_alive_timeout_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 < value < 3600.0):
                raise ValueError(f"{name} must be in (0, 3600) s, got {value!r}")
        if not 1024 <= self.max_header_bytes <= 1 << 20:
            raise ValueError(f"max_header_bytes must be in 1024..1048576, got {self.max_header_bytes!r}")
        if not 1 <= self.max_connections <= 65536:
            raise ValueError(f"max_connections must be in 1..65536, got {self.max_connections!r}")


def header_timeout_protocol(header_timeout_s: float) -> type[asyncio.Protocol]:
    """uvicorn's h11 protocol with a timeout on each request's headers (docs/security.md, "HTTP limits").

    Parameters
    ----------
    header_timeout_s : float
        In s.

    Returns
    -------
    protocol_class : type
        A subclass of ``uvicorn.protocols.http.h11_impl.H11Protocol``, to pass as ``uvicorn.Config(http=...)``.
    """
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class HeaderTimeoutH11Protocol(H11Protocol):
        _header_timer: asyncio.TimerHandle | None = None

        def _awaiting_headers(self) -> bool:
            return self.conn.their_state is h11.IDLE

        def _arm_header_timer(self) -> None:
            if self._header_timer is None:
                self._header_timer = self.loop.call_later(header_timeout_s, self._header_timeout)

        def _disarm_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _header_timeout(self) -> None:
            self._header_timer = None
            if self._awaiting_headers() and not self.transport.is_closing():
                logger.debug("closing a connection whose request headers did not arrive within %.3g s (%s)",
                             header_timeout_s, self.client)
                self.transport.close()

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            self._arm_header_timer()

        def data_received(self, data: bytes) -> None:
            if self._awaiting_headers():
                self._arm_header_timer()  # no-op while armed: the deadline counts from the request's first byte
            super().data_received(data)
            if not self._awaiting_headers():
                self._disarm_header_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm_header_timer()
            super().connection_lost(exc)

    HeaderTimeoutH11Protocol.__name__ = HeaderTimeoutH11Protocol.__qualname__ = "HeaderTimeoutH11Protocol"
    return HeaderTimeoutH11Protocol


def uvicorn_options(limits: HttpLimits) -> dict[str, Any]:
    """Keyword arguments of ``uvicorn.Config`` that apply ``limits`` (h11 with a header timeout)."""
    return {
        "http": header_timeout_protocol(limits.header_timeout_s),
        "h11_max_incomplete_event_size": limits.max_header_bytes,
        "timeout_keep_alive": limits.keep_alive_timeout_s,
        "limit_concurrency": limits.max_connections,
    }
