"""Language labelling (paper section 3 and appendix A.1.3) through any OpenAI-compatible endpoint.

The paper's five-level prompt goes to ``POST {base_url}/chat/completions`` with a few frames of the
clip as base64 JPEG data URLs (vLLM, DashScope's compatible mode, a local server all speak this).
The reply must be exactly one JSON object matching :class:`LabelResponse`; anything else counts as
a failed attempt and is retried with back-off, up to ``max_retries``. A semaphore bounds how many
requests are in flight. The model's ``Invalid`` verdict drops the clip.

With no endpoint configured, :func:`fallback_label` uses the dataset's native instructions or the
job's, and the episode records ``instruction_source`` accordingly.
"""

from __future__ import annotations

import asyncio
import base64
import json
import random
from dataclasses import dataclass, field
from importlib import resources
from typing import Literal

import httpx
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

PROMPT: str = resources.files("services.curation").joinpath("labelling_prompt.txt").read_text()

#: the prompt's word limits per level
WORD_LIMITS = {"level1": 5, "level2": 15, "level3": 30, "level4": 50, "level5": 100}


class LanguageInstructions(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    level1: str
    level2: str
    level3: str
    level4: str
    level5: str


class LabelResponse(BaseModel):
    """The prompt's output format, validated strictly (no extra keys, exact status words)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    status: Literal["Valid", "Invalid"]
    language_instructions: LanguageInstructions

    @model_validator(mode="after")
    def _levels(self) -> "LabelResponse":
        li = self.language_instructions.model_dump()
        if self.status == "Invalid":
            if any(v.strip() for v in li.values()):
                raise ValueError("an Invalid verdict must come with empty strings for all five levels")
            return self
        for k, limit in WORD_LIMITS.items():
            words = len(li[k].split())
            if words == 0:
                raise ValueError(f"{k} is empty in a Valid verdict")
            # a little slack over the prompt's maximum: the limits are guidance to the model
            if words > int(limit * 1.5) + 1:
                raise ValueError(f"{k} has {words} words (limit {limit})")
        return self

    def levels(self) -> list[str]:
        li = self.language_instructions
        return [li.level1, li.level2, li.level3, li.level4, li.level5]


@dataclass
class LabelResult:
    ok: bool  # a verdict was obtained (Valid or Invalid)
    valid: bool
    instructions: list[str]
    source: str  # "vlm", "native", "job", "none"
    attempts: int = 0
    error: str = ""
    raw: str = ""


@dataclass
class LabelConfig:
    base_url: str  # e.g. http://127.0.0.1:8000/v1
    model: str = "qwen3.5-vl-plus"
    api_key: str | None = None
    max_concurrency: int = 4
    max_retries: int = 3
    timeout_s: float = 60.0
    n_frames: int = 8
    temperature: float = 0.0
    json_mode: bool = False  # send response_format={"type": "json_object"} (servers that support it)
    backoff_s: float = 0.5
    extra_headers: dict = field(default_factory=dict)


class LabelError(RuntimeError):
    pass


def parse_reply(text: str) -> LabelResponse:
    """Strict: the whole reply is one JSON object of the prompt's format."""
    return LabelResponse.model_validate_json(text.strip())


def build_messages(frames_jpeg: list[bytes], prompt: str = PROMPT) -> list[dict]:
    content: list[dict] = [{"type": "text", "text": prompt}]
    for b in frames_jpeg:
        url = "data:image/jpeg;base64," + base64.b64encode(b).decode("ascii")
        content.append({"type": "image_url", "image_url": {"url": url}})
    return [{"role": "user", "content": content}]


def pick_frames(n_total: int, n: int) -> list[int]:
    if n_total <= n:
        return list(range(n_total))
    return [int(round(i * (n_total - 1) / (n - 1))) for i in range(n)] if n > 1 else [n_total // 2]


class LabelClient:
    """Async client with a concurrency limit and retries; safe to share across clips."""

    def __init__(self, cfg: LabelConfig) -> None:
        self.cfg = cfg
        self._sem: asyncio.Semaphore | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    def _semaphore(self) -> asyncio.Semaphore:
        loop = asyncio.get_running_loop()
        if self._sem is None or self._loop is not loop:
            self._sem, self._loop = asyncio.Semaphore(self.cfg.max_concurrency), loop
        return self._sem

    async def alabel(self, frames_jpeg: list[bytes], client: httpx.AsyncClient | None = None) -> LabelResult:
        cfg = self.cfg
        own = client is None
        client = client or httpx.AsyncClient(timeout=cfg.timeout_s)
        headers = {"Content-Type": "application/json", **cfg.extra_headers}
        if cfg.api_key:
            headers["Authorization"] = f"Bearer {cfg.api_key}"
        body: dict = {"model": cfg.model, "messages": build_messages(frames_jpeg), "temperature": cfg.temperature}
        if cfg.json_mode:
            body["response_format"] = {"type": "json_object"}
        url = cfg.base_url.rstrip("/") + "/chat/completions"
        last_err, raw = "", ""
        try:
            for attempt in range(1, cfg.max_retries + 2):
                try:
                    async with self._semaphore():
                        r = await client.post(url, json=body, headers=headers)
                    if r.status_code in (429, 500, 502, 503, 504):
                        last_err = f"HTTP {r.status_code}"
                    elif r.status_code != 200:
                        return LabelResult(False, False, [], "vlm", attempt, f"HTTP {r.status_code}: {r.text[:200]}")
                    else:
                        raw = _content_of(r)
                        resp = parse_reply(raw)
                        return LabelResult(True, resp.status == "Valid", resp.levels() if resp.status == "Valid" else [],
                                           "vlm", attempt, "", raw)
                except (ValidationError, ValueError, KeyError, TypeError, json.JSONDecodeError) as e:
                    last_err = f"malformed reply: {str(e).splitlines()[0][:200]}"
                except httpx.HTTPError as e:
                    last_err = f"{type(e).__name__}: {e}"
                if attempt <= cfg.max_retries:
                    await asyncio.sleep(cfg.backoff_s * (2 ** (attempt - 1)) * (0.5 + random.random()))
            return LabelResult(False, False, [], "vlm", cfg.max_retries + 1, last_err, raw)
        finally:
            if own:
                await client.aclose()

    def label(self, frames_jpeg: list[bytes]) -> LabelResult:
        return asyncio.run(self.alabel(frames_jpeg))

    async def alabel_many(self, clips: list[list[bytes]]) -> list[LabelResult]:
        async with httpx.AsyncClient(timeout=self.cfg.timeout_s) as c:
            return list(await asyncio.gather(*(self.alabel(f, c) for f in clips)))


def _content_of(r: httpx.Response) -> str:
    data = r.json()
    content = data["choices"][0]["message"]["content"]
    if isinstance(content, list):  # some servers return content parts
        content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
    if not isinstance(content, str):
        raise TypeError("message content is not text")
    return content


def fallback_label(native: list[str] | None, job: list[str] | None) -> LabelResult:
    """No endpoint: native instructions win, then the job's; otherwise the episode has none."""
    if native:
        return LabelResult(True, True, list(native), "native")
    if job:
        return LabelResult(True, True, list(job), "job")
    return LabelResult(True, True, [], "none")
