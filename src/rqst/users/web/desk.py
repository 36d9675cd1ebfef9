"""The desk between the loop and the page: one query asked at a time, an answer taken
only for the query shown, acknowledged once stored, and undo as the desk's state.

A query is a trajectory to label (a :class:`~rqst.types.Query`: a class per transition) or
a comparison (a :class:`~rqst.types.Pair`: one answer, PREFER_A, PREFER_B, EQUAL or
ABSTAIN). A comparison's answer is taken only once the page has fetched every image of it
(`shown`), so nothing is answered unseen."""

from __future__ import annotations

import threading
import time
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rqst.loop import Undo
from rqst.types import ABSTAIN, COMPARISON_ANSWERS, Pair, Query

MAX_BODY = 64 * 1024
"""Largest request body accepted, in bytes."""
ACK_TIMEOUT_S = 60.0
"""Longest a label's request waits for the loop to commit it before answering 503."""
HISTORY = 5
"""Answers shown on the page, the latest last."""
LOCAL_HOSTS = ("localhost", "127.0.0.1", "[::1]")
"""Names of this machine that a `Host` header may always give."""
WILDCARDS = ("0.0.0.0", "::", "")
"""Hosts that mean "every address of this machine"."""


class DeskClosed(Exception):
    """The web app stopped while the loop was waiting for a label."""


@dataclass
class _Pending:
    id: int
    query: Query | Pair
    labels: np.ndarray | None = None
    """The answer: a label per transition, or a comparison's one answer."""
    stored: bool = False
    images: frozenset[Any] | None = None
    """A comparison's images the page must fetch before it is answered (None: not known
    yet, so none has been shown)."""
    shown: set[Any] = field(default_factory=set)
    """Those fetched so far."""

    @property
    def is_pair(self) -> bool:
        return isinstance(self.query, Pair)


Answer = list[int] | str
"""An answer in the page's list of the last ones: labels, or a comparison's as a word."""


@dataclass
class LabelDesk:
    """The one query being asked, between the loop's thread and the web app's.

    Args:
        n_classes: labels are class indices in [0, n_classes) or ABSTAIN (-1).
        first: queries of the run already answered (on resume), so ids and progress go on.
        total: queries in the whole run.
        history: the run's answers so far, as (query number, labels), oldest first (a
            comparison's as its word, `A`, `B`, `equal` or `can't tell`); the desk adds
            each one stored and drops each one undone.
        run_dir: the run's directory as the person gave it (shown when the run ends).
    """

    n_classes: int
    first: int = 0
    total: int | None = None
    history: list[tuple[int, Answer]] = field(default_factory=list)
    run_dir: str | None = None
    status: str = "preparing the first query (fitting R̂ on the initial data, synthesising)"
    _cond: threading.Condition = field(default_factory=threading.Condition, repr=False)
    _current: _Pending | None = None
    _asked: int = 0
    _answered: int = 0
    _since_refit: int = 0
    """Answers stored since R̂ was last refitted: the ones an undo may still take back."""
    _undo: str | None = None
    """An undo's course: "wanted" (asked by a page), "raised" (the loop is replaying),
    "done" (the query is asked again), "late" (a refit used the label first)."""
    _closed: bool = False
    _polled: float = float("-inf")
    """When a page last asked for the state (time.monotonic)."""
    _told: bool = False
    """A page has been told that the run finished."""
    results: str | None = None
    """Once the run finished: the file holding its results."""

    # The loop's side.
    def ask(self, query: Query) -> np.ndarray:
        """Shows `query` and waits for its labels (called by the loop's thread)."""
        return self._ask(query)

    def ask_pair(self, pair: Pair) -> int:
        """Shows `pair` and waits for its answer (called by the loop's thread)."""
        return int(self._ask(pair)[0])

    def _ask(self, query: Query | Pair) -> np.ndarray:
        with self._cond:
            if self._closed:
                raise DeskClosed("the web labelling app has stopped")
            if self._undo == "raised":  # the loop took the last answer back: ask it again
                self._undo = "done"
                self._answered -= 1
                self._since_refit -= 1
                if self.history:
                    self.history.pop()
            if self._undo == "wanted":  # asked while the loop was between queries
                self._undo = "raised"
                raise Undo
            self._asked += 1
            pending = self._current = _Pending(self.first + self._asked, query)
            what = "comparison" if isinstance(query, Pair) else "labels"
            self.status = f"waiting for your {what}"
            self._cond.notify_all()
            self._cond.wait_for(
                lambda: self._closed or pending.labels is not None or self._undo == "wanted"
            )
            if pending.labels is None and self._undo == "wanted":
                self._undo = "raised"
                self._current = None
                self.status = "undoing your last label (replaying this round's queries)"
                self._cond.notify_all()
                raise Undo
            if pending.labels is None:
                raise DeskClosed("the web labelling app stopped before the query was labelled")
            return pending.labels

    def stored(self) -> None:
        """The loop committed the last answer: acknowledge it, and say what comes next."""
        with self._cond:
            if self._current is not None and self._current.labels is not None:
                labels, pair = self._current.labels, self._current.is_pair
                self._current.stored = True
                self._current = None
                self._answered += 1
                self._since_refit += 1
                answer: Answer = COMPARISON_ANSWERS[int(labels[0])] if pair else labels.tolist()
                self.history.append((self.first + self._answered, answer))
                del self.history[:-HISTORY]
                if self._all_labelled():
                    self.status = (
                        f"every query is labelled ({self.total} of {self.total}), so none can "
                        "be undone any more; refitting R̂ on them and running the final "
                        "evaluation (this may take minutes)"
                    )
                else:
                    self.status = (
                        "preparing the next query (synthesising; refitting R̂ after a round)"
                    )
                self._cond.notify_all()

    def refitted(self) -> None:
        """The loop refitted R̂ on every answer so far: none can be undone any more."""
        with self._cond:
            self._since_refit = 0
            if self._undo == "wanted":
                self._undo = "late"
            if self._all_labelled() and not self._closed:
                self.status = (
                    f"every query is labelled ({self.total} of {self.total}) and evaluated; "
                    "saving the results"
                )
            self._cond.notify_all()

    def _all_labelled(self) -> bool:
        """Whether the run's last query is answered: the loop asks nothing more."""
        return self.total is not None and self.first + self._answered >= self.total

    def close(self, status: str = "the run has finished", results: str | None = None) -> None:
        """Ends the desk; the first reason given is the one the page shows, with the file
        holding the run's results (`results`), when it finished."""
        with self._cond:
            if not self._closed:
                self.status = status
                self.results = results
            self._closed = True
            self._cond.notify_all()

    def wait_until_told(self, timeout_s: float) -> None:
        """After `close`: waits (at most `timeout_s`) until a page that polled in the last
        5 s has been told the run ended."""
        with self._cond:
            if time.monotonic() - self._polled < 5.0:
                self._cond.wait_for(lambda: self._told, timeout_s)

    # The web app's side.
    def current(self) -> _Pending | None:
        with self._cond:
            return self._current if self._current and self._current.labels is None else None

    def progress(self) -> dict[str, Any]:
        with self._cond:
            self._polled = time.monotonic()
            if self._closed and not self._told:
                self._told = True
                self._cond.notify_all()
            return {
                "answered": self.first + self._answered,
                "total": self.total,
                "status": self.status,
                "finished": self._closed,
                "can_undo": self._since_refit > 0 and not self._closed and not self._all_labelled(),
                "history": [
                    {"query": n, "compared": a} if isinstance(a, str) else {"query": n, "labels": a}
                    for n, a in self.history
                ],
                "run_dir": self.run_dir,
                "results": self.results,
            }

    def undo(self) -> tuple[int, dict[str, Any]]:
        """Takes back the last stored answer, so its query is asked again; returns the
        HTTP status and body: 200 once the store has retracted it (the labels stay in its
        `retracted` table) and the query is being asked again; 409 if there is none to
        undo (R̂ was refitted on it, or nothing was answered here yet)."""
        nothing = {"error": "nothing to undo: R̂ has already been refitted on every label given"}
        with self._cond:
            if self._all_labelled() and not self._closed:
                return 409, {
                    "error": "nothing to undo: every query is labelled and the run is "
                    "finishing; it asks nothing more"
                }
            if self._since_refit <= 0 or self._closed or self._undo in ("wanted", "raised"):
                return 409, nothing
            self._undo = "wanted"
            self._cond.notify_all()
            settled = ("done", "late")
            self._cond.wait_for(lambda: self._undo in settled or self._closed, ACK_TIMEOUT_S)
            outcome, self._undo = self._undo, None
            if outcome == "done":
                return 200, {"undone": True, "query": self._current.id if self._current else None}
            if outcome == "late":
                return 409, nothing
            return 503, {"error": "the run did not undo the label; it may have stopped"}

    def answer(self, query_id: Any, labels: Any) -> tuple[int, dict[str, Any]]:
        """Takes the labels of query `query_id`; returns the HTTP status and body.

        200 once the loop has stored them; 409 for a query that is not the one being asked
        (already answered, or unknown); 422 for labels of the wrong number or class.
        Nothing is stored unless the answer is 200.
        """
        with self._cond:
            pending = self._current
            if not isinstance(query_id, int) or isinstance(query_id, bool):
                return 422, {"error": "`query` must be the integer id of the query asked"}
            if pending is None or pending.id != query_id or pending.labels is not None:
                now = pending.id if pending is not None and pending.labels is None else None
                return 409, {
                    "error": f"query {query_id} is not the one being asked (now: {now}); "
                    "it was answered already, or never asked"
                }
            if isinstance(pending.query, Pair):
                return 409, {
                    "error": f"query {query_id} is a comparison: send its answer to /api/compare"
                }
            length = pending.query.length
            if (
                not isinstance(labels, list)
                or len(labels) != length
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in labels)
            ):
                return 422, {"error": f"`labels` must be a list of {length} integers"}
            bad = [v for v in labels if v != ABSTAIN and not 0 <= v < self.n_classes]
            if bad:
                return 422, {
                    "error": f"unknown class {bad[0]}: use 0..{self.n_classes - 1}, or "
                    f"{ABSTAIN} to abstain"
                }
            return self._take(pending, np.asarray(labels, np.int32))

    def _take(self, pending: _Pending, labels: np.ndarray) -> tuple[int, dict[str, Any]]:
        """Hands an answer to the loop and waits until it is stored (lock held)."""
        pending.labels = labels
        self._cond.notify_all()
        self._cond.wait_for(lambda: pending.stored or self._closed, ACK_TIMEOUT_S)
        if not pending.stored:
            what = "comparison" if pending.is_pair else "label"
            return 503, {"error": f"the run did not store the {what}; it may have stopped"}
        return 200, {"stored": pending.id}

    def expect(self, query_id: int, images: Collection[Any]) -> None:
        """The page is to fetch these images of comparison `query_id` before answering it."""
        with self._cond:
            pending = self._current
            if pending is not None and pending.id == query_id and pending.images is None:
                pending.images = frozenset(images)

    def shown(self, query_id: int, image: Any) -> None:
        """The page fetched `image` of comparison `query_id`."""
        with self._cond:
            pending = self._current
            if pending is not None and pending.id == query_id:
                pending.shown.add(image)

    def compare(self, query_id: Any, answer: Any) -> tuple[int, dict[str, Any]]:
        """Takes the answer to comparison `query_id`; returns the HTTP status and body.

        200 once the loop has stored it; 409 for a query that is not the comparison being
        asked, or one whose images the page has not all fetched yet; 422 for an answer
        that is none of 0 (A), 1 (B), 2 (equal), -1 (can't tell). Nothing is stored unless
        the answer is 200.
        """
        with self._cond:
            pending = self._current
            if not isinstance(query_id, int) or isinstance(query_id, bool):
                return 422, {"error": "`query` must be the integer id of the comparison asked"}
            if pending is None or pending.id != query_id or pending.labels is not None:
                now = pending.id if pending is not None and pending.labels is None else None
                return 409, {
                    "error": f"query {query_id} is not the one being asked (now: {now}); "
                    "it was answered already, or never asked"
                }
            if not isinstance(pending.query, Pair):
                return 409, {
                    "error": f"query {query_id} asks for labels, not a comparison: send them "
                    "to /api/label"
                }
            codes = ", ".join(f"{code} ({word})" for code, word in COMPARISON_ANSWERS.items())
            if (
                not isinstance(answer, int)
                or isinstance(answer, bool)
                or answer not in COMPARISON_ANSWERS
            ):
                return 422, {"error": f"`answer` must be one of {codes}; got {answer!r}"}
            if pending.images is None or not pending.images <= pending.shown:
                return 409, {
                    "error": f"comparison {query_id} is not shown yet: answer it once both of "
                    "its sides have loaded"
                }
            return self._take(pending, np.asarray([answer], np.int32))
