"""What one fuzzing target met: cases, escapes, hangs and recovery, in one row of the table."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

EXAMPLES = 20  # escapes and hangs described in full; the rest only counted


@dataclass
class Tally:
    """``escapes``: an exception that left the code under test (or an error it logged with a
    traceback); ``hangs``: a case that did not finish, or a target that did not come back, in
    its time limit; ``recovery_s``: per burst, how long until the target worked again."""

    target: str
    cases: int = 0
    escapes: int = 0
    hangs: int = 0
    outcomes: Counter[str] = field(default_factory=Counter)
    recovery_s: list[float] = field(default_factory=list)
    examples: list[str] = field(default_factory=list)
    figures: dict[str, Any] = field(default_factory=dict)
    skipped: str = ""

    def escape(self, what: str) -> None:
        self.escapes += 1
        self._example(f"escape: {what}")

    def hang(self, what: str) -> None:
        self.hangs += 1
        self._example(f"hang: {what}")

    def _example(self, text: str) -> None:
        if len(self.examples) < EXAMPLES:
            self.examples.append(text)

    def row(self) -> dict[str, Any]:
        rec = [r for r in self.recovery_s if math.isfinite(r)]
        return {
            "target": self.target,
            "cases": self.cases,
            "escapes": self.escapes,
            "hangs": self.hangs,
            "recovery_max_s": max(rec) if rec else None,
            "recovery_s": self.recovery_s,
            "outcomes": dict(self.outcomes.most_common()),
            "examples": self.examples,
            "figures": self.figures,
            "skipped": self.skipped,
        }
