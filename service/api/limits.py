"""Request-body size and time limits as ASGI middleware: refuse a declared oversized body at
once, stop a streamed one as soon as the count passes the limit (413 problem+json,
connection closed), so an upload is never buffered beyond the limit; and stop a body that
is still arriving when the upload deadline passes (408), so a client trickling bytes holds
nothing for long."""

from __future__ import annotations

import asyncio
import json
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from autoragdoll.service.problems import PROBLEM_MEDIA_TYPE, problem


class BodyTooLarge(Exception):
    """Raised from ``receive`` once the body passes the limit."""


class UploadTimeout(Exception):
    """Raised from ``receive`` once the body has not arrived by the deadline."""


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_body_bytes: int, deadline_s: float = 120.0) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.deadline_s = deadline_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_body_bytes:
            await self._refuse(send, f"declared body of {declared} bytes")
            return
        state = {"received": 0, "exceeded": False, "started": False, "late": False,
                 "complete": False}
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.deadline_s

        async def limited_receive() -> Message:
            if state["complete"]:  # body done: later receives only wait for a disconnect
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), max(0.0, deadline - loop.time()))
            except TimeoutError:
                state["late"] = True
                raise UploadTimeout from None
            if message["type"] == "http.request":
                state["received"] += len(message.get("body", b""))
                if state["received"] > self.max_body_bytes:
                    state["exceeded"] = True
                    raise BodyTooLarge
                state["complete"] = not message.get("more_body", False)
                if not state["complete"] and loop.time() > deadline:
                    state["late"] = True
                    raise UploadTimeout
            return message

        async def guarded_send(message: Message) -> None:
            if state["exceeded"] or state["late"]:  # the app's view of a cut body is replaced
                return
            state["started"] = state["started"] or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except (BodyTooLarge, UploadTimeout):
            pass
        if state["started"]:
            return
        if state["exceeded"]:
            await self._refuse(send, f"body passed {self.max_body_bytes} bytes")
        elif state["late"]:
            doc = problem("upload-timeout", f"the request body did not arrive within "
                          f"{self.deadline_s:g} s (received {state['received']} bytes)")
            await _send_problem(send, doc)

    async def _refuse(self, send: Send, what: str) -> None:
        doc = problem("content-too-large", f"{what}; the limit is {self.max_body_bytes} bytes "
                      "(file plus multipart overhead)")
        await _send_problem(send, doc)


async def _send_problem(send: Send, doc: dict[str, Any]) -> None:
    """Answer ``doc`` and close the connection (the rest of the body is never read)."""
    body = json.dumps(doc).encode()
    await send({"type": "http.response.start", "status": int(doc["status"]), "headers": [
        (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
        (b"content-length", str(len(body)).encode()), (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None
