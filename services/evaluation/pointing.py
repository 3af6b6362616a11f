"""Does the backbone ground an instruction in the image? Greedy pointing on held-out scenes.

Reads a grounding export (``egosteer sim grounding``, seeds the training export never used), asks the
checkpoint's backbone each record's first question (the task instruction, "Point to where the hand should
act."), decodes its answer greedily and scores the point against the truth, in Qwen3-VL's [0, 1000]
units. The baseline is one constant point per task, the mean of its true points: a backbone that points no
better than that has not learned where the instruction's object is.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from shared.points import cell_centre, format_point, parse_point, point_cell

#: A point "hits" when it is this close to the truth (5 % of the image side on the [0, 1000] scale: ~6 px at 128x96).
HIT_RADIUS = 50.0


class Pointer:
    """Greedy decoding of one answer from a checkpoint's backbone (no KV cache: answers are ~8 tokens)."""

    def __init__(self, checkpoint: Path | str, max_new_tokens: int = 12) -> None:
        import torch

        from services.policy.model.checkpoint import load_checkpoint
        from services.policy.model.tokenizer import special_token_ids
        from services.trainer.vlm import VLMEncoder

        torch.set_num_threads(1)
        ck = load_checkpoint(checkpoint)
        self.model, self.config = ck.model, ck.config
        self.tok = ck.transform.tokenizer
        self.encoder = VLMEncoder(ck.config, self.tok, max_tokens=4096)
        self.end = special_token_ids(self.tok)["<|im_end|>"]
        self.max_new = max_new_tokens

    def answer(self, root: Path | str, image: str, question: str) -> str:
        import torch

        from services.trainer.vlm import collate_vlm

        item = self.encoder.encode(str(root), {"images": [image], "texts": [{"user": question, "assistant": ""}]})
        first = int(np.argmax(item["labels"] != -100))  # the empty answer's <|im_end|>: the prompt ends here
        ids = list(item["input_ids"][:first])
        out: list[int] = []
        bb = self.model.backbone
        with torch.no_grad():
            for _ in range(self.max_new):
                x = dict(item, input_ids=np.asarray(ids + out, np.int64),
                         labels=np.full(len(ids) + len(out), -100, np.int64),
                         mm_token_type_ids=(np.asarray(ids + out) == self.config.backbone.image_token_id).astype(np.int64))
                b = collate_vlm([x], pad_id=0)
                h = bb.qwen(input_ids=b["input_ids"], attention_mask=b["attention_mask"], pixel_values=b["pixel_values"],
                            image_grid_thw=b["image_grid_thw"], mm_token_type_ids=b["mm_token_type_ids"],
                            use_cache=False).last_hidden_state
                bb.qwen.rope_deltas = None
                nxt = int(bb.vlm_logits(h[:, -1]).argmax(-1))
                if nxt == self.end:
                    break
                out.append(nxt)
        return self.tok.decode(out)

    def cell(self, xy: tuple[float, float], image_hw: tuple[int, int] | None = None) -> int:
        """The merged image token that holds a [0, 1000] point, at the model's image size."""
        b, i = self.config.backbone, self.config.inputs
        h, w = image_hw or (i.image_height, i.image_width)
        unit = b.patch_size * b.spatial_merge_size
        return point_cell(xy[0], xy[1], w // unit, h // unit)

    def head_point(self, root: Path | str, image: str, question: str) -> str:
        """The pointer head's answer: the centre of the image token it scores highest, as "(x, y)"."""
        import torch

        from services.trainer.vlm import collate_vlm

        bb, b = self.model.backbone, self.config.backbone
        if bb.point_head is None:
            raise ValueError("this checkpoint has no pointer head (backbone.point_head_dim is 0)")
        item = self.encoder.encode(str(root), {"images": [image], "texts": [{"user": question, "assistant": ""}]})
        first = int(np.argmax(item["labels"] != -100))  # the prompt ends here; its last token is the query
        x = dict(item, input_ids=item["input_ids"][:first], labels=item["labels"][:first],
                 mm_token_type_ids=item["mm_token_type_ids"][:first])
        batch = collate_vlm([x], pad_id=0)
        with torch.no_grad():
            h = bb.qwen(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                        pixel_values=batch["pixel_values"], image_grid_thw=batch["image_grid_thw"],
                        mm_token_type_ids=batch["mm_token_type_ids"], use_cache=False).last_hidden_state
            bb.qwen.rope_deltas = None
            scores, _ = bb.point_scores(h, batch["input_ids"], torch.tensor([[0, first - 1, 0]]))
        _, gh, gw = item["grid"]
        m = b.spatial_merge_size
        cx, cy = cell_centre(int(scores[0].argmax()), gw // m, gh // m)
        return format_point(round(cx), round(cy))


def evaluate_pointing(checkpoint: Path | str, data_dir: Path | str, limit: int | None = None,
                      progress: Callable[[dict[str, Any]], None] | None = None, head: bool = False) -> dict[str, Any]:
    """Score the first question of each record (at most ``limit``); per task and overall. ``head``: score
    the pointer head's token choice (its centre) instead of the decoded text answer."""
    root = Path(data_dir)
    rows = [json.loads(line) for line in (root / "data.jsonl").read_text().splitlines() if line.strip()]
    rows = rows[:limit] if limit else rows
    if not rows:
        raise ValueError(f"{root}/data.jsonl has no records")
    pointer = Pointer(checkpoint)
    results = []
    for r in rows:
        q, truth_text = r["texts"][0]["user"], r["texts"][0]["assistant"]
        truth = parse_point(truth_text)
        if truth is None:
            continue
        ans = (pointer.head_point if head else pointer.answer)(root, r["images"][0], q)
        res = {"task": r.get("meta", {}).get("task", "?"), "truth": truth, "answer": ans, "point": parse_point(ans)}
        if head:  # did it pick the token that holds the truth? (its centre can be ~60 units off even then)
            res["same_token"] = res["point"] is not None and pointer.cell(res["point"]) == pointer.cell(truth)
        results.append(res)
        if progress is not None:
            progress(res)
    if head:  # the constant point's token, for the same-token count of the baseline
        means = {t: np.mean([r["truth"] for r in results if r["task"] == t], 0) for t in {r["task"] for r in results}}
        for r in results:
            r["baseline_same_token"] = pointer.cell(tuple(means[r["task"]])) == pointer.cell(r["truth"])
    return summarize(results)


def summarize(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Parse rate, mean / median error, hits within :data:`HIT_RADIUS`, and the constant-point baseline.

    The baseline points every record at its task's mean true point: it knows the task, not the scene.
    """
    by_task: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        by_task.setdefault(r["task"], []).append(r)
    task_mean = {t: np.array([r["truth"] for r in rs], float).mean(0) for t, rs in by_task.items()}

    def block(rs: list[dict[str, Any]]) -> dict[str, Any]:
        parsed = [r for r in rs if r["point"] is not None]
        err = np.array([np.hypot(*(np.array(r["point"], float) - r["truth"])) for r in parsed])
        base = np.array([np.hypot(*(np.array(r["truth"], float) - task_mean[r["task"]])) for r in rs])
        same = [r["same_token"] for r in rs if "same_token" in r]
        base_same = [r["baseline_same_token"] for r in rs if "baseline_same_token" in r]
        return {"n": len(rs), "parsed": len(parsed), **({"same_token": int(sum(same))} if same else {}),
                **({"baseline_same_token": int(sum(base_same))} if base_same else {}),
                "mean_error": float(err.mean()) if len(err) else None,
                "median_error": float(np.median(err)) if len(err) else None,
                "hits": int((err <= HIT_RADIUS).sum()),
                "baseline_mean_error": float(base.mean()), "baseline_hits": int((base <= HIT_RADIUS).sum())}

    rows = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in r.items()} for r in results]
    return {"all": block(results), "per_task": {t: block(rs) for t, rs in sorted(by_task.items())},
            "hit_radius": HIT_RADIUS, "results": rows}
