"""Instructions the policy never saw in training: rule-based rewrites of a task's own instruction.

The steerability check of the learning loop (issue 8, item 3) asks whether a policy follows the
*meaning* of an instruction or only its template. Training sees every task's template paraphrases
(``Task.instructions()``, three levels); the rewrites here use phrasings no template uses (a
request wrapper, the hand moved to the front, verb swaps), keep every word that names the target
(colour, object, hand), and are checked against the task's whole template set, so the evaluator
can report them apart as "unseen paraphrases". Deterministic in (instruction, seed).
"""

from __future__ import annotations

import re
from collections.abc import Iterable

import numpy as np

#: verb phrases at the start of a gist instruction -> phrasings no task template uses
VERB_SWAPS: dict[str, tuple[str, ...]] = {
    "pick up": ("grab", "take hold of and raise"),
    "grasp": ("grab", "get a grip on"),
    "lift": ("hoist", "bring up"),
    "put": ("set", "deposit"),
    "drop": ("let go of", "deposit"),
    "place": ("set", "deposit"),
    "press": ("hit", "poke"),
    "push": ("shove", "nudge"),
    "open": ("pull open", "get open"),
    "pull out": ("draw out", "pull open"),
    "close": ("shut down", "flip shut"),
    "shut": ("flip shut", "close up"),
    "fold": ("flip", "fold down"),
    "raise": ("hoist", "bring up"),
    "stack": ("pile", "set"),
    "move": ("carry", "bring"),
    "hand over": ("pass", "transfer"),
    "wipe": ("scrub", "rub"),
    "insert": ("slot", "fit"),
    "turn": ("rotate", "twist"),
    "upright": ("stand up", "set upright"),
}

WRAPPERS: tuple[str, ...] = (
    "Could you {body}?",
    "Please {body}, thanks.",
    "I need you to {body}.",
    "Your job now: {body}.",
    "Go ahead and {body}.",
)

_HAND = re.compile(r"\s*(?:with|using) (the left hand|the right hand|both hands)\b", re.IGNORECASE)


class ParaphraseError(ValueError):
    """No rewrite of this instruction differs from every template (never seen for the built-in tasks)."""


def _body(instruction: str) -> str:
    s = instruction.strip().rstrip(".!?")
    return s[:1].lower() + s[1:]


def _swap_verb(body: str, k: int) -> str:
    low = body.lower()
    for verb in sorted(VERB_SWAPS, key=len, reverse=True):
        if low.startswith(verb + " "):
            alts = VERB_SWAPS[verb]
            return alts[k % len(alts)] + body[len(verb):]
    return body


def _hand_first(body: str) -> tuple[str, str] | None:
    """("with your left hand", rest) when the instruction names the hand at its end."""
    m = _HAND.search(body)
    if not m:
        return None
    hand = m.group(1).lower().replace("the ", "your ")
    return f"with {hand}", (body[: m.start()] + body[m.end():]).strip()


def candidates(instruction: str, seed: int) -> list[str]:
    """Rewrites of ``instruction`` in a seed-dependent order (all keep the target's words)."""
    rng = np.random.default_rng([int(seed), 0x9A4A])
    body = _body(instruction)
    forms: list[tuple[str, str]] = []  # (lead, body)
    for k in range(2):
        swapped = _swap_verb(body, k)
        forms.append(("", swapped))
        hf = _hand_first(swapped)
        if hf is not None:
            forms.append(hf)
    forms = list(dict.fromkeys(forms))
    out = []
    for w in rng.permutation(len(WRAPPERS)):
        for lead, f in (forms[i] for i in rng.permutation(len(forms))):
            text = WRAPPERS[int(w)].format(body=f)
            if lead:
                text = f"{lead}, {text[:1].lower()}{text[1:]}"
            out.append(text[:1].upper() + text[1:])
    return list(dict.fromkeys(out))


def unseen_paraphrase(instruction: str, seed: int, seen: Iterable[str]) -> str:
    """The first rewrite of ``instruction`` that is none of ``seen`` (case and punctuation ignored)."""
    norm = {_norm(s) for s in seen}
    for c in candidates(instruction, seed):
        if _norm(c) not in norm:
            return c
    raise ParaphraseError(f"every rewrite of {instruction!r} is a template instruction")


def _norm(s: str) -> str:
    return re.sub(r"[^a-z0-9 ]", "", s.lower()).strip()
