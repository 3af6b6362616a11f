"""A local stand-in for an OpenAI-compatible VLM endpoint (tests and offline demos).

Speaks ``POST /v1/chat/completions`` like vLLM does and answers with the labelling format. Its
``mode`` picks the behaviour: ``valid``, ``invalid``, ``malformed`` (not JSON), ``fenced`` (JSON in
a markdown fence, which the strict parser refuses), ``flaky`` (the first ``fail_first`` requests
return HTTP 503 or malformed text, then valid), ``error`` (HTTP 500 always). It records what it was
sent so tests can check the prompt and the images.
"""

from __future__ import annotations

import base64
import json
import socket
import threading
import time
from dataclasses import dataclass, field

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

VALID_REPLY = {
    "status": "Valid",
    "language_instructions": {
        "level1": "Place the lid on the cup.",
        "level2": "Put the lid onto the paper cup and take it off again.",
        "level3": "The white lid sits above the paper cup on the table; it ends fully seated on the rim.",
        "level4": "Hold the cup steady with the left hand; grip the lid edge with the right thumb and index finger and press down.",
        "level5": "Grip the cup with the left hand near the base. Lift the lid with the right hand. Align the lid above the cup. Press downward until fully seated. Release the lid.",
    },
}
INVALID_REPLY = {"status": "Invalid", "language_instructions": {f"level{i}": "" for i in range(1, 6)}}


@dataclass
class StandInState:
    mode: str = "valid"
    fail_first: int = 1
    delay_s: float = 0.0
    requests: list[dict] = field(default_factory=list)
    in_flight: int = 0
    max_in_flight: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


def make_app(state: StandInState) -> FastAPI:
    app = FastAPI(title="stand-in VLM")

    @app.post("/v1/chat/completions")
    async def chat(req: Request):
        import asyncio

        body = await req.json()
        with state.lock:
            state.requests.append(body)
            n = len(state.requests)
            state.in_flight += 1
            state.max_in_flight = max(state.max_in_flight, state.in_flight)
        try:
            if state.delay_s:
                await asyncio.sleep(state.delay_s)
            images = [p for m in body.get("messages", []) for p in (m.get("content") or [])
                      if isinstance(p, dict) and p.get("type") == "image_url"]
            for p in images:  # must be decodable JPEG data URLs
                url = p["image_url"]["url"]
                assert url.startswith("data:image/jpeg;base64,")
                assert base64.b64decode(url.split(",", 1)[1])[:2] == b"\xff\xd8"
            mode = state.mode
            if mode == "flaky" and n <= state.fail_first:
                if n % 2:
                    return JSONResponse({"error": "overloaded"}, status_code=503)
                mode = "malformed"
            elif mode == "flaky":
                mode = "valid"
            if mode == "error":
                return JSONResponse({"error": "boom"}, status_code=500)
            text = {
                "valid": json.dumps(VALID_REPLY),
                "invalid": json.dumps(INVALID_REPLY),
                "malformed": '{"status": "Valid", "language_instructions": {"level1": "Open the',
                "fenced": "```json\n" + json.dumps(VALID_REPLY) + "\n```",
            }[mode]
            return {
                "id": f"chatcmpl-{n}", "object": "chat.completion", "created": int(time.time()),
                "model": body.get("model", "stand-in"),
                "choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": text}}],
                "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
            }
        finally:
            with state.lock:
                state.in_flight -= 1

    return app


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class StandInServer:
    """uvicorn on 127.0.0.1 and a random port, in a thread; ``with StandInServer() as s: s.base_url``."""

    def __init__(self, mode: str = "valid", **kw) -> None:
        import uvicorn

        self.state = StandInState(mode=mode, **kw)
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}/v1"
        config = uvicorn.Config(make_app(self.state), host="127.0.0.1", port=self.port, log_level="warning",
                                lifespan="off")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> "StandInServer":
        self.thread.start()
        t0 = time.time()
        while not self.server.started:
            if time.time() - t0 > 10:
                raise RuntimeError("stand-in server did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=5)
