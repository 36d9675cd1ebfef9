"""A person labelling queries at a terminal prompt.

Every answer is validated before it is returned (and the loop stores it before it is
used), so a typo is asked again instead of being stored, and a run interrupted with
Ctrl-C keeps every label given so far: `rqst run --resume RUN_DIR` asks only for the rest.
A comparison (two trajectories, A and B) is answered the same way, with one key: `a`, `b`,
`e` (equal) or `?` (can't tell).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from rqst.domain import describe_states
from rqst.loop import User
from rqst.types import ABSTAIN, COMPARISON_ANSWERS, EQUAL, PREFER_A, PREFER_B, Pair, Query

ABSTAIN_WORDS = ("a", "abstain", "?", "skip")
COMPARISON_WORDS: dict[str, int] = {
    "a": PREFER_A,
    "b": PREFER_B,
    "e": EQUAL,
    "=": EQUAL,
    "equal": EQUAL,
    "?": ABSTAIN,
    "can't tell": ABSTAIN,
    "cant tell": ABSTAIN,
}
"""A comparison's answers at the prompt (in any case), by the words a person types."""
COMPARISON_CHOICES = "a (A is better), b (B is better), e or = (equal), ? (can't tell)"


class TerminalUser(User):
    """Asks for one class per transition: a class name, its first letter, its index, or
    `a` to abstain.

    Args:
        class_names: the domain's classes, in index order.
        describe: renders transition t of a query as text (default: the state vectors).
        describe_pair: renders a comparison as text (default: each side's transitions by
            `describe`, A's then B's).
        ask: reads one answer (default: `input`); tests pass a scripted one.
        say: prints a line (default: `print`).
        first: queries of the run already answered (on resume), so the count goes on.
        total: queries in the whole run (None: not shown).
    """

    name = "terminal"

    def __init__(
        self,
        class_names: Sequence[str],
        describe: Callable[[Query, int], str] | None = None,
        *,
        describe_pair: Callable[[Pair], str] | None = None,
        ask: Callable[[str], str] | None = None,
        say: Callable[[str], None] | None = None,
        first: int = 0,
        total: int | None = None,
    ) -> None:
        self.class_names = tuple(class_names)
        self.describe = describe or describe_states
        self.describe_pair = describe_pair or self._sides
        # Looked up when called, not bound here, so a redirected input/print is honoured.
        self.ask = ask or (lambda prompt: input(prompt))
        self.say = say or (lambda line: print(line, flush=True))
        self.asked, self.total = first, total
        self._answers: dict[str, int] = {}
        for i, name in enumerate(self.class_names):
            for key in (name.lower(), str(i)):
                self._answers.setdefault(key, i)
        initials = [name[0].lower() for name in self.class_names]
        for i, letter in enumerate(initials):
            if initials.count(letter) == 1 and letter not in ABSTAIN_WORDS:
                self._answers.setdefault(letter, i)
        for word in ABSTAIN_WORDS:
            self._answers[word] = ABSTAIN

    @property
    def choices(self) -> str:
        """The prompt's list of accepted answers."""
        named = [f"{i}={n}" for i, n in enumerate(self.class_names)]
        return ", ".join(named) + ", a=abstain"

    def parse(self, answer: str) -> int | None:
        """The class index for an answer, ABSTAIN, or None if it is not understood."""
        return self._answers.get(answer.strip().lower())

    def label(self, queries: Sequence[Query]) -> list[np.ndarray]:
        out = []
        for query in queries:
            self.asked += 1
            of = f" of {self.total}" if self.total else ""
            self.say(f"\nquery {self.asked}{of} (from {query.source}):")
            labels = []
            for t in range(query.length):
                self.say("  " + self.describe(query, t))
                while True:
                    try:
                        answer = self.ask(f"  label [{self.choices}]: ")
                    except EOFError:
                        raise InputEnded() from None
                    value = self.parse(answer)
                    if value is not None:
                        break
                    self.say(f"  not understood; answer one of: {self.choices}")
                labels.append(value)
            out.append(np.asarray(labels, np.int32))
        return out

    def _sides(self, pair: Pair) -> str:
        lines = []
        for side, query in (("A", pair.a), ("B", pair.b)):
            lines.append(f"side {side}:")
            lines += ["  " + self.describe(query, t) for t in range(query.length)]
        return "\n".join(lines)

    def compare(self, pairs: Sequence[Pair]) -> list[int]:
        """One answer per pair: which side is better, equal, or can't tell (a typo is asked
        again, listing the keys)."""
        out = []
        for pair in pairs:
            self.asked += 1
            of = f" of {self.total}" if self.total else ""
            self.say(f"\ncomparison {self.asked}{of} (from {pair.source}): which is better?")
            self.say("  " + self.describe_pair(pair).replace("\n", "\n  "))
            while True:
                try:
                    answer = self.ask(f"  better [{COMPARISON_CHOICES}]: ")
                except EOFError:
                    raise InputEnded() from None
                value = COMPARISON_WORDS.get(answer.strip().lower())
                if value is not None:
                    break
                self.say(f"  not understood; answer one of: {COMPARISON_CHOICES}")
            self.say(f"  answered: {COMPARISON_ANSWERS[value]}")
            out.append(value)
        return out


class InputEnded(KeyboardInterrupt):
    """The labeller's input ended (end of file) at a prompt: the run stops as at Ctrl-C,
    keeping every label already given, and can be resumed."""
